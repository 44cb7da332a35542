"""Loading weights made by other frameworks (PyTorch T2M-GPT and the T2M evaluator)."""
