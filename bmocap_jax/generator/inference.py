"""`Generator`: the one inference wrapper of the text-to-motion transformer (eval mode)."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from bmocap_jax.generator import gpt as gpt_lib
from bmocap_jax.generator import sampling

Array = jax.Array


def _batched(x, ndim: int, what: str) -> Array:
    a = jnp.asarray(x)
    if a.ndim == ndim - 1:
        return a[None]
    if a.ndim != ndim:
        raise ValueError(f"{what}: expected {ndim} dims (batch first), got shape {a.shape}")
    return a


@dataclasses.dataclass
class Generator:
    """A text-to-motion transformer with its params and config; dropout off."""

    model: gpt_lib.Text2MotionTransformer
    params: dict
    config: gpt_lib.GPTConfig
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    def logits(self, clip_feature, codes) -> Array:
        """(B, clip_dim), (B, L) with L <= block_size - 1 -> (B, L + 1, K + 1) (jitted).

        Position 0 is the text slot; position j predicts token j.
        """
        clip = _batched(jnp.asarray(clip_feature, jnp.float32), 2, "clip_feature")
        idx = _batched(jnp.asarray(codes, jnp.int32), 2, "codes")
        if clip.shape[-1] != self.config.clip_dim or idx.shape[0] != clip.shape[0]:
            raise ValueError(
                f"logits: clip_feature {clip.shape} and codes {idx.shape} must share the batch; "
                f"clip_dim is {self.config.clip_dim}"
            )
        return gpt_lib.logits(self.params, clip, idx, self.model)

    def sample(self, clip_feature, key: Array | None = None, greedy: bool = True,
               empty: str = "substitute", prefix=None, prefix_lengths=None
               ) -> tuple[Array, Array]:
        """(B, clip_dim) -> (tokens (B, block_size - 1) padded with PAD = K + 1, lengths (B,)).

        Stops at END (not included); greedy argmax, or the full categorical distribution with
        `key`; `empty` decides what a row that picks END first becomes (see generator.sampling).
        `prefix` (B, P) codes with `prefix_lengths` (B,) continues those codes instead.
        """
        clip = _batched(jnp.asarray(clip_feature, jnp.float32), 2, "clip_feature")
        if not greedy and key is None:
            raise ValueError("categorical sampling (greedy=False) needs key=jax.random.key(...)")
        if empty not in sampling.EMPTY_POLICIES:
            raise ValueError(f"empty must be one of {sampling.EMPTY_POLICIES}, got {empty!r}")
        if prefix is not None:
            prefix = _batched(jnp.asarray(prefix, jnp.int32), 2, "prefix")
            prefix_lengths = jnp.asarray(prefix_lengths, jnp.int32).reshape(-1)
            if prefix.shape[0] != clip.shape[0] or prefix_lengths.shape != (clip.shape[0],):
                raise ValueError(
                    f"prefix {prefix.shape} and prefix_lengths {prefix_lengths.shape} must have "
                    f"the batch of clip_feature ({clip.shape[0]})"
                )
            if prefix.shape[1] > self.config.block_size - 1:
                raise ValueError(
                    f"a prefix of {prefix.shape[1]} tokens leaves no room: the generator makes "
                    f"at most {self.config.block_size - 1}"
                )
        tokens, lengths = sampling.sample_transformer(
            self.params,
            clip,
            None if greedy else key,
            model=self.model,
            greedy=greedy,
            empty="keep" if empty == "raise" else empty,
            prefix=prefix,
            prefix_lengths=prefix_lengths,
        )
        sampling.check_empty(lengths, empty)
        return tokens, lengths
