"""`Tokenizer`: the one inference wrapper of the VQ-VAE, for models trained here and T2M-GPT's.

Method names say which features they take or give: `*_raw` work on unnormalised HumanML3D
features (and need the normaliser), `*_normalized` on features already normalised.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp
import numpy as np

from bmocap_jax.configs.tokenizer import TokenizerConfig
from bmocap_jax.errors import DataError
from bmocap_jax.features.normalization import Normalizer
from bmocap_jax.tokenizer import steps
from bmocap_jax.tokenizer.model import VQVAE


def _batched(x, ndim: int, what: str) -> tuple[np.ndarray, bool]:
    a = np.asarray(x)
    if a.ndim == ndim - 1:
        return a[None], True
    if a.ndim != ndim:
        raise ValueError(f"{what}: expected {ndim} dims (batch first), got shape {a.shape}")
    return a, False


def _mask(mask):
    return None if mask is None else jnp.asarray(mask)


@dataclasses.dataclass
class Tokenizer:
    """A VQ-VAE with its variables, normaliser (None when unknown) and config; jitted calls,
    numpy in and out. Inputs may be batched (B, T, D) or one clip (T, D)."""

    model: VQVAE
    variables: dict
    normalizer: Normalizer | None
    config: TokenizerConfig
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def downsampling(self) -> int:
        return self.model.downsampling

    @property
    def num_codes(self) -> int:
        return self.model.num_codes

    def stats(self) -> Normalizer:
        if self.normalizer is None:
            raise DataError(
                "this tokenizer has no normalisation statistics: convert T2M-GPT weights with "
                "--meta (its meta mean.npy/std.npy), or use the *_normalized methods"
            )
        return self.normalizer

    def normalize(self, features) -> np.ndarray:
        return np.asarray(self.stats().normalize(jnp.asarray(features, jnp.float32)))

    def denormalize(self, x) -> np.ndarray:
        return np.asarray(self.stats().denormalize(jnp.asarray(x, jnp.float32)))

    def encode_normalized(self, x, mask=None) -> np.ndarray:
        """Normalised features (B, T, D), T a multiple of the downsampling -> codes (B, T / 4)."""
        xb, single = _batched(np.asarray(x, np.float32), 3, "encode")
        if xb.shape[-1] != self.model.input_dim:
            raise ValueError(f"encode: features must be {self.model.input_dim}-dim, got {xb.shape}")
        codes = np.asarray(steps.encode(self.variables, jnp.asarray(xb), _mask(mask), self.model))
        return codes[0] if single else codes

    def encode_raw(self, features, mask=None) -> np.ndarray:
        """Unnormalised features (B, T, D) -> codes (B, T / 4)."""
        return self.encode_normalized(self.normalize(features), mask)

    def decode_normalized(self, codes, mask=None) -> np.ndarray:
        """Codes (B, L) -> normalised features (B, 4 L, D)."""
        cb, single = _batched(np.asarray(codes, np.int32), 2, "decode")
        out = np.asarray(steps.decode(self.variables, jnp.asarray(cb), _mask(mask), self.model))
        return out[0] if single else out

    def decode_raw(self, codes, mask=None) -> np.ndarray:
        """Codes (B, L) -> unnormalised features (B, 4 L, D)."""
        cb, single = _batched(np.asarray(codes, np.int32), 2, "decode")
        out = steps.decode(self.variables, jnp.asarray(cb), _mask(mask), self.model)
        out = np.asarray(self.stats().denormalize(out))
        return out[0] if single else out

    def reconstruct_raw(self, features, mask=None) -> tuple[np.ndarray, np.ndarray]:
        """Unnormalised features (B, T, D) -> (unnormalised reconstruction, codes (B, T / 4))."""
        x = self.stats().normalize(jnp.asarray(features, jnp.float32))
        recon, codes = steps.reconstruct(self.variables, x, _mask(mask), self.model)
        return np.asarray(self.stats().denormalize(recon)), np.asarray(codes)

    def decode_samples_normalized(self, tokens, lengths) -> tuple[np.ndarray, np.ndarray]:
        """Sampled (tokens (B, L), lengths (B,)) -> (normalised features (B, 4 L, D), frame mask).

        Padding (PAD = K + 1 is no code) becomes code 0 and is masked out, so each row decodes
        exactly as it would alone at its own length.
        """
        tb, _ = _batched(np.asarray(tokens, np.int32), 2, "tokens")
        valid = np.arange(tb.shape[1])[None, :] < np.asarray(lengths)[:, None]
        out = self.decode_normalized(np.where(valid, tb, 0), valid)
        return out, np.repeat(valid, self.downsampling, axis=1)
