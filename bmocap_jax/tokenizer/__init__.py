"""The motion tokenizer: T2M-GPT's VQ-VAE with an EMA codebook held in a Flax collection."""
