"""Derived PRNG keys: seed -> stream name -> step -> item, always by `fold_in`.

A key depends only on (seed, stream, indices), never on how many keys were drawn before, so a
resumed run, a different chunking or a different worker count sees the same randomness.
Streams: params, dropout, quantizer, corrupt, sample, evolution, data, eval.
"""

from __future__ import annotations

import zlib

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.random import threefry2x32_p

STREAMS = (
    "params",
    "dropout",
    "quantizer",
    "corrupt",
    "sample",
    "evolution",
    "data",
    "eval",
    "init",
)


def stream_id(name: str) -> int:
    """Stable 31-bit id of a stream name (crc32), independent of Python's hash seed."""
    return zlib.crc32(name.encode("utf-8")) & 0x7FFFFFFF


def root_key(seed: int) -> jax.Array:
    """Typed key for a seed."""
    return jax.random.key(int(seed))


def stream_key(key_or_seed, name: str, *indices) -> jax.Array:
    """fold_in(root, stream id of `name`), then fold_in each index in order (ints or arrays).

    `name` must be one of STREAMS: a misspelt stream would silently give other randomness.
    """
    if name not in STREAMS:
        raise ValueError(f"unknown PRNG stream {name!r}; streams are {', '.join(STREAMS)}")
    is_key = isinstance(key_or_seed, jax.Array) and jax.dtypes.issubdtype(
        key_or_seed.dtype, jax.dtypes.prng_key
    )
    key = key_or_seed if is_key else root_key(int(key_or_seed))
    key = jax.random.fold_in(key, stream_id(name))
    for index in indices:
        key = jax.random.fold_in(key, index)
    return key


DROPOUT_LEVELS = 1 << 16  # dropout draws are 16-bit: 4 per threefry2x32 call


def dropout_mask(key: jax.Array, shape: tuple[int, ...], rate: float) -> tuple[jax.Array, float]:
    """(keep mask of `shape`, keep probability) for inverted dropout at `rate`.

    Each element gets a 16-bit uniform draw and is dropped when it is below
    round(rate * 2^16), so the keep probability is 1 - that / 2^16 (0.900006 for rate 0.1):
    divide by it, not by 1 - rate, and the expectation is exact. The draws are the halves of the
    words of threefry2x32 at counters (0, i), the hash `jax.random.bits` uses with partitionable
    threefry; one hash call gives four draws where `jax.random.bernoulli` spends one per element
    (about 3.5x less work). A pure function of (key, index): the same on any device count.
    """
    data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    if data.shape != (2,) or data.dtype != jnp.uint32:
        raise ValueError(
            f"dropout_mask needs a threefry2x32 key, got key data {data.dtype}{list(data.shape)}"
        )
    threshold = int(round(float(rate) * DROPOUT_LEVELS))
    size = int(np.prod(shape))
    words = -(-size // 4)
    counter = jnp.arange(words, dtype=jnp.uint32)
    a, b = threefry2x32_p.bind(data[0], data[1], jnp.zeros_like(counter), counter)
    draws = jnp.stack([a & 0xFFFF, a >> 16, b & 0xFFFF, b >> 16], axis=-1).reshape(-1)[:size]
    return draws.reshape(shape) >= threshold, 1.0 - threshold / DROPOUT_LEVELS
