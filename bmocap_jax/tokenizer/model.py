"""The VQ-VAE: encoder -> EMA quantizer -> decoder, T2M-GPT's architecture in (B, T, C) layout.
Variables 'params' and 'codebook'; a training call needs mutable=['codebook'] and a 'quantizer'
PRNG stream. `dtype` is the encoder's and decoder's compute dtype (float32 or bfloat16); params
and the codebook are float32, the quantizer works in float32 and reconstructions come back as
float32. See docs/tokenizer.md#the-model and docs/tokenizer.md#mixed-precision.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from bmocap_jax.tokenizer.encdec import Decoder, Encoder, downsample_mask
from bmocap_jax.tokenizer.quantizer import EMAQuantizer

Array = jax.Array


class VQVAE(nn.Module):
    input_dim: int = 263
    width: int = 512
    code_dim: int = 512
    num_codes: int = 512
    down_t: int = 2
    stride_t: int = 2
    depth: int = 3
    dilation_growth: int = 3
    activation: str = "relu"
    mu: float = 0.99
    reset_threshold: float = 1.0
    reset_every: int = 1
    reset_source: str = "batch"
    reset_stats: bool = False
    chunk_size: int = 4096
    dtype: Any = jnp.float32  # compute dtype of the encoder and decoder

    @property
    def downsampling(self) -> int:
        return self.stride_t**self.down_t

    def setup(self):
        common = dict(down_t=self.down_t, stride_t=self.stride_t, depth=self.depth,
                      growth=self.dilation_growth, activation=self.activation, dtype=self.dtype)
        self.encoder = Encoder(width=self.width, code_dim=self.code_dim, **common)
        self.decoder = Decoder(output_dim=self.input_dim, width=self.width, **common)
        self.quantizer = EMAQuantizer(
            num_codes=self.num_codes,
            code_dim=self.code_dim,
            mu=self.mu,
            reset_threshold=self.reset_threshold,
            reset_every=self.reset_every,
            reset_source=self.reset_source,
            reset_stats=self.reset_stats,
            chunk_size=self.chunk_size,
        )

    def __call__(
        self,
        x: Array,
        mask: Array | None = None,
        train: bool = False,
        step: Array | None = None,
        window_weights: Array | None = None,
    ):
        """x (B, T, D) normalised features, T a multiple of the downsampling -> (recon, aux).
        `window_weights` (B,) weigh each window's latents in the quantizer's commitment loss and
        EMA statistics (tokenizer.losses.source_weights)."""
        z = self.encoder(x, mask)
        code_mask = downsample_mask(mask, self.downsampling)
        latent_weights = (
            None
            if window_weights is None
            else jnp.broadcast_to(window_weights[:, None], z.shape[:2])
        )
        q, aux = self.quantizer(z, code_mask, train=train, step=step,
                                latent_weights=latent_weights)
        return self.decoder(q, code_mask).astype(jnp.float32), aux

    def encode(self, x: Array, mask: Array | None = None) -> Array:
        """(B, T, D) -> (B, T / downsampling) int32 codes (padded positions are meaningless)."""
        return self.quantizer.quantize(self.encoder(x, mask))

    def decode(self, codes: Array, mask: Array | None = None) -> Array:
        """(B, L) codes -> (B, L * downsampling, D); `mask` (B, L) marks valid tokens."""
        return self.decoder(self.quantizer.lookup(codes), mask).astype(jnp.float32)
