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


# ---- dropout_mask: 16-bit draws from threefry2x32 at counters (0, i)


def test_dropout_draws_hash_the_counters_as_jax_random_bits_does():
    """The two words of each threefry2x32 call, xor-ed, are what jax.random.bits returns for
    the same counters: the mask is built on the library's own hash of (key, index)."""
    from jax.extend.random import threefry2x32_p

    key = jax.random.key(7)
    counter = jax.numpy.arange(1000, dtype=np.uint32)
    k = jax.random.key_data(key)
    a, b = threefry2x32_p.bind(k[0], k[1], jax.numpy.zeros_like(counter), counter)
    with jax.threefry_partitionable(True):
        expected = jax.random.bits(key, (1000,), np.uint32)
    np.testing.assert_array_equal(np.asarray(a) ^ np.asarray(b), np.asarray(expected))
    # and the mask's draws are exactly those words cut in four 16-bit halves
    keep, _ = rng.dropout_mask(key, (4000,), 0.5)
    halves = np.stack([np.asarray(a) & 0xFFFF, np.asarray(a) >> 16,
                       np.asarray(b) & 0xFFFF, np.asarray(b) >> 16], -1).reshape(-1)
    np.testing.assert_array_equal(np.asarray(keep), halves >= 32768)


@pytest.mark.parametrize("rate", [0.1, 0.5, 0.9])
def test_dropout_keeps_the_stated_share_and_states_it_exactly(rate):
    shape = (64, 51, 100)  # 326,400 draws, not a multiple of 4 per row
    keep, keep_prob = rng.dropout_mask(jax.random.key(3), shape, rate)
    assert keep.shape == shape and keep.dtype == np.bool_
    assert keep_prob == 1.0 - round(rate * 65536) / 65536
    assert abs(keep_prob - (1.0 - rate)) < 1e-5
    n = np.prod(shape)
    share = float(np.mean(np.asarray(keep)))
    assert abs(share - keep_prob) < 5 * np.sqrt(keep_prob * (1 - keep_prob) / n)


def test_dropout_masks_depend_on_the_key_only():
    k = jax.random.key(11)
    a, _ = rng.dropout_mask(k, (3, 50), 0.3)
    b, _ = rng.dropout_mask(k, (3, 50), 0.3)
    c, _ = rng.dropout_mask(jax.random.fold_in(k, 1), (3, 50), 0.3)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.mean(np.asarray(a) != np.asarray(c)) > 0.2
    # a mask is a prefix-stable function of the flat index: a longer draw starts with a shorter one
    long, _ = rng.dropout_mask(k, (301,), 0.3)
    short, _ = rng.dropout_mask(k, (150,), 0.3)
    np.testing.assert_array_equal(np.asarray(long)[:150], np.asarray(short))


def test_dropout_rates_at_the_ends():
    keep0, p0 = rng.dropout_mask(jax.random.key(0), (10, 10), 0.0)
    keep1, p1 = rng.dropout_mask(jax.random.key(0), (10, 10), 1.0)
    assert p0 == 1.0 and bool(np.all(np.asarray(keep0)))
    assert p1 == 0.0 and not bool(np.any(np.asarray(keep1)))


def test_dropout_mask_rejects_a_key_that_is_not_threefry():
    with pytest.raises(ValueError, match="threefry2x32"):
        rng.dropout_mask(jax.random.key(0, impl="rbg"), (4,), 0.1)
