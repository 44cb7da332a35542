"""The text-to-motion generator: T2M-GPT's transformer (gpt.py) and batched sampling
(sampling.py)."""
