"""Direct tests of bmocap_jax.rng: stream names, stable ids and key derivation by fold_in only."""

from __future__ import annotations

import zlib

import jax
import numpy as np
import pytest

from bmocap_jax import rng


def data(key) -> np.ndarray:
    return np.asarray(jax.random.key_data(key))


@pytest.mark.parametrize("name", ["param", "Params", "", "noise"])
def test_unknown_stream_is_rejected_by_name(name):
    with pytest.raises(ValueError, match=repr(name)):
        rng.stream_key(0, name)


def test_every_listed_stream_is_accepted():
    for name in rng.STREAMS:
        assert data(rng.stream_key(0, name)).shape == (2,)


def test_stream_id_is_crc32_and_distinct():
    for name in rng.STREAMS:
        expected = zlib.crc32(name.encode("utf-8")) & 0x7FFFFFFF
        assert rng.stream_id(name) == expected
        assert 0 <= rng.stream_id(name) < 2**31
    assert len({rng.stream_id(n) for n in rng.STREAMS}) == len(rng.STREAMS)
    # a literal: a change of the id scheme (it would change every run's randomness) is seen
    assert rng.stream_id("params") == 265162483


def test_stream_key_is_fold_in_of_stream_id_then_indices():
    expected = jax.random.fold_in(
        jax.random.fold_in(jax.random.fold_in(jax.random.key(7), rng.stream_id("dropout")), 3), 5
    )
    np.testing.assert_array_equal(data(rng.stream_key(7, "dropout", 3, 5)), data(expected))


def test_same_triple_same_key_regardless_of_draw_history():
    first = data(rng.stream_key(3, "sample", 4, 2))
    for name in rng.STREAMS:  # drawing other keys in between changes nothing
        rng.stream_key(3, name, 9)
    np.testing.assert_array_equal(data(rng.stream_key(3, "sample", 4, 2)), first)


def test_different_seed_stream_or_indices_give_different_keys():
    keys = {
        "base": rng.stream_key(0, "params", 1, 2),
        "seed": rng.stream_key(1, "params", 1, 2),
        "stream": rng.stream_key(0, "dropout", 1, 2),
        "index": rng.stream_key(0, "params", 1, 3),
        "order": rng.stream_key(0, "params", 2, 1),
        "fewer": rng.stream_key(0, "params", 1),
        "none": rng.stream_key(0, "params"),
    }
    as_tuples = {k: tuple(data(v).tolist()) for k, v in keys.items()}
    assert len(set(as_tuples.values())) == len(as_tuples), as_tuples
    streams = {tuple(data(rng.stream_key(0, n)).tolist()) for n in rng.STREAMS}
    assert len(streams) == len(rng.STREAMS)


def test_int_seed_equals_root_key():
    for seed in (0, 1, 12345):
        np.testing.assert_array_equal(
            data(rng.stream_key(seed, "eval", 6)),
            data(rng.stream_key(rng.root_key(seed), "eval", 6)),
        )
    np.testing.assert_array_equal(data(rng.root_key(5)), data(jax.random.key(5)))


def test_array_indices_equal_int_indices():
    import jax.numpy as jnp

    np.testing.assert_array_equal(
        data(rng.stream_key(2, "quantizer", jnp.int32(11))),
        data(rng.stream_key(2, "quantizer", 11)),
    )


def test_stream_key_under_jit_with_traced_index_matches_eager():
    f = jax.jit(lambda step: jax.random.key_data(rng.stream_key(rng.root_key(4), "dropout", step)))
    np.testing.assert_array_equal(np.asarray(f(8)), data(rng.stream_key(4, "dropout", 8)))
