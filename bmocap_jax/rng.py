"""Derived PRNG keys: seed -> stream name -> step -> item, always by `fold_in`.

A key depends only on (seed, stream, indices), never on how many keys were drawn before, so a
resumed run, a different chunking or a different worker count sees the same randomness.
Streams: params, dropout, quantizer, corrupt, sample, evolution, data, eval.
"""

from __future__ import annotations

import zlib

import jax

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
