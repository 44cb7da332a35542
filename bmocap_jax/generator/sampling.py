"""Batched autoregressive sampling with a per-row done mask (one compiled loop, no Python break):
T2M-GPT's one-sequence sampling rule for a whole batch, with an explicit choice for END as the
first pick. See docs/interop.md#generating-with-the-transformer.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.generator import gpt

Array = jax.Array

EMPTY_POLICIES = ("substitute", "keep", "raise")

# step_fn(state, previous_token (B,) int32, position () int32) -> (logits (B, V), new state).
# Position 0 is the text slot (previous_token is meaningless there); position k >= 1 receives the
# token picked at step k - 1.
StepFn = Callable[[Any, Array, Array], tuple[Array, Any]]


def pick(logits: Array, key: Array | None, position: Array, greedy: bool) -> Array:
    """Greedy argmax (first index on ties) or a categorical draw keyed by fold_in(key, position)."""
    if greedy:
        return jnp.argmax(logits, axis=-1).astype(jnp.int32)
    if key is None:
        raise ValueError("categorical sampling needs a PRNG key (pass key=jax.random.key(...))")
    return jax.random.categorical(
        jax.random.fold_in(key, position), logits.astype(jnp.float32), axis=-1
    ).astype(jnp.int32)


def sample(
    step_fn: StepFn,
    state: Any,
    batch_size: int,
    *,
    max_tokens: int,
    end_token: int,
    pad_token: int,
    key: Array | None = None,
    greedy: bool = True,
    empty: str = "substitute",
    empty_token: int = 1,
    prefix: Array | None = None,
    prefix_lengths: Array | None = None,
) -> tuple[Array, Array]:
    """Sample until END (or `max_tokens`) for every row -> (tokens (B, max_tokens), lengths (B,)).

    Slots at and after a row's length hold `pad_token`. Pure and jittable (wrap it in jax.jit
    with the static arguments fixed); `empty` is 'substitute', 'keep' or 'raise' (the latter
    behaves like 'keep' here; call `check_empty` on the result outside jit).

    Continuation: `prefix` (B, P) codes and `prefix_lengths` (B,) force row b's first
    prefix_lengths[b] tokens (teacher forcing through the same cached steps); sampling takes over
    after them, so a continued row's length is at least its prefix length.
    """
    if empty not in EMPTY_POLICIES:
        raise ValueError(f"empty must be one of {EMPTY_POLICIES}, got {empty!r}")
    if not greedy and key is None:
        raise ValueError("categorical sampling needs a PRNG key (pass key=jax.random.key(...))")
    b = batch_size
    if (prefix is None) != (prefix_lengths is None):
        raise ValueError("continuation needs both prefix and prefix_lengths")
    if prefix is not None:
        room = max_tokens - prefix.shape[1]
        prefix = jnp.pad(jnp.asarray(prefix, jnp.int32), ((0, 0), (0, max(room, 0))))
        prefix_lengths = jnp.asarray(prefix_lengths, jnp.int32)
    init = (
        state,
        jnp.zeros((), jnp.int32),  # position
        jnp.zeros((b,), jnp.int32),  # previous pick
        jnp.zeros((b,), bool),  # done
        jnp.full((b, max_tokens), pad_token, jnp.int32),
        jnp.zeros((b,), jnp.int32),  # lengths
    )

    def cond(carry):
        _, position, _, done, _, _ = carry
        return jnp.logical_and(position < max_tokens, ~jnp.all(done))

    def body(carry):
        state, position, prev, done, tokens, lengths = carry
        logits, state = step_fn(state, prev, position)
        token = pick(logits, key, position, greedy)
        if prefix is not None:
            forced = jax.lax.dynamic_index_in_dim(prefix, position, axis=1, keepdims=False)
            token = jnp.where(position < prefix_lengths, forced, token)
        stop = token == end_token
        write = jnp.logical_and(~done, ~stop)
        column = jnp.where(write, token, pad_token)
        tokens = jax.lax.dynamic_update_slice(tokens, column[:, None], (0, position))
        return (
            state,
            position + 1,
            token,
            jnp.logical_or(done, stop),
            tokens,
            lengths + write.astype(jnp.int32),
        )

    _, _, _, _, tokens, lengths = jax.lax.while_loop(cond, body, init)
    if empty == "substitute":
        none = lengths == 0
        tokens = tokens.at[:, 0].set(jnp.where(none, empty_token, tokens[:, 0]))
        lengths = jnp.where(none, 1, lengths)
    return tokens, lengths


def check_empty(lengths, empty: str) -> None:
    """Raise ValueError under empty='raise' when some row picked END first (call outside jit)."""
    if empty == "raise":
        rows = np.flatnonzero(np.asarray(lengths) == 0)
        if rows.size:
            raise ValueError(
                f"END was the first pick for rows {rows.tolist()} (T2M-GPT raises here; "
                "empty='substitute' uses the single token 1 as its evaluators do)"
            )


def transformer_step_fn(model, params: dict, clip: Array) -> StepFn:
    """A `StepFn` for `gpt.Text2MotionTransformer` with its key/value cache as the state."""

    def step(cache, prev, position):
        return model.apply({"params": params}, prev, clip, position, cache, method=type(model).step)

    return step


@partial(jax.jit, static_argnames=("model", "greedy", "empty", "empty_token"))
def sample_transformer(
    params: dict,
    clip: Array,
    key: Array | None = None,
    *,
    model: gpt.Text2MotionTransformer,
    greedy: bool = True,
    empty: str = "substitute",
    empty_token: int = 1,
    prefix: Array | None = None,
    prefix_lengths: Array | None = None,
) -> tuple[Array, Array]:
    """Codes for each CLIP feature (B, clip_dim) -> (tokens (B, block_size - 1), lengths (B,)).

    Padding is PAD = K + 1; one compile per batch size (and per greedy / empty choice, and with
    or without a `prefix` to continue, see `sample`).
    """
    step = transformer_step_fn(model, params, clip)
    cache = gpt.init_cache(model, clip.shape[0], jnp.float32)
    return sample(
        step,
        cache,
        clip.shape[0],
        max_tokens=model.block_size - 1,
        end_token=model.num_codes,
        pad_token=model.num_codes + 1,
        key=key,
        greedy=greedy,
        empty=empty,
        empty_token=empty_token,
        prefix=prefix,
        prefix_lengths=prefix_lengths,
    )
