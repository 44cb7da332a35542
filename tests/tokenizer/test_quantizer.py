"""The EMA quantizer against hand computations: init, nearest code, EMA, reset, straight-through."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax.tokenizer.quantizer import (
    EMAQuantizer,
    candidate_rows,
    nearest_code,
    perplexity_from_counts,
)


def run(q, variables, z, train=True, step=0, mask=None, key=0):
    return q.apply(
        variables,
        z,
        mask,
        train=train,
        step=jnp.int32(step),
        rngs={"quantizer": jax.random.key(key)},
        mutable=["codebook"],
    )


def book(variables):
    return {k: np.asarray(v) for k, v in variables["codebook"].items()}


def test_nearest_code_chunked_matches_brute_force_and_breaks_ties_low():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(37, 5)).astype(np.float32)
    codes = rng.normal(size=(23, 5)).astype(np.float32)
    codes[17] = codes[3]  # duplicate: the lower index must win
    x[0] = codes[3]
    brute = np.argmin(((x[:, None] - codes[None]) ** 2).sum(-1), axis=1)
    for chunk in (4, 7, 23, 64):
        idx, dist = nearest_code(jnp.asarray(x), jnp.asarray(codes), chunk)
        np.testing.assert_array_equal(idx, brute)
        np.testing.assert_allclose(dist, ((x - codes[brute]) ** 2).sum(-1), atol=1e-4)
    assert int(nearest_code(jnp.asarray(x), jnp.asarray(codes), 4)[0][0]) == 3


def test_first_batch_initialises_from_first_k_latents():
    q = EMAQuantizer(num_codes=4, code_dim=2, mu=0.9)
    z = jnp.arange(12, dtype=jnp.float32).reshape(1, 6, 2)
    variables = q.init({"params": jax.random.key(0)}, z)
    assert not book(variables)["initialized"]
    _, updates = run(q, variables, z)
    b = book(updates)
    assert b["initialized"]
    first4 = np.arange(8, dtype=np.float32).reshape(4, 2)
    # init: codewords = ema_sum = rows 0..3, counts 1; then the same batch's EMA update
    # rows 0..3 map to themselves; rows 4,5 ([8,9], [10,11]) are nearest to code 3 ([6,7])
    counts = np.array([1, 1, 1, 3], np.float32)
    sums = np.array([[0, 1], [2, 3], [4, 5], [6 + 8 + 10, 7 + 9 + 11]], np.float32)
    np.testing.assert_allclose(b["ema_count"], 0.9 * 1 + 0.1 * counts, rtol=1e-6)
    np.testing.assert_allclose(b["ema_sum"], 0.9 * first4 + 0.1 * sums, rtol=1e-6)
    np.testing.assert_allclose(b["codewords"], b["ema_sum"] / b["ema_count"][:, None], rtol=1e-6)


def test_small_batch_initialisation_tiles_with_noise():
    x = jnp.arange(6, dtype=jnp.float32).reshape(3, 2)
    rows = np.asarray(candidate_rows(x, jnp.ones(3), 7, jax.random.key(1)))
    expected = np.asarray(x)[np.arange(7) % 3]
    noise = rows - expected
    assert 0 < np.abs(noise).max() < 0.05  # std 0.01 / sqrt(2)
    assert np.abs(noise).min() > 0  # noise on every copy, the first included
    exact = np.asarray(candidate_rows(jnp.tile(x, (3, 1)), jnp.ones(9), 7, jax.random.key(1)))
    np.testing.assert_array_equal(exact, np.asarray(jnp.tile(x, (3, 1)))[:7])  # N >= K: no noise
    # padded rows are skipped: candidates come from valid rows only
    padded = np.asarray(
        candidate_rows(
            jnp.concatenate([x, 100 + x]), jnp.array([1, 1, 1, 0, 0, 0.0]), 3, jax.random.key(0)
        )
    )
    assert np.abs(padded).max() < 10


def test_restored_codebook_is_never_reinitialised():
    q = EMAQuantizer(num_codes=4, code_dim=2, mu=0.5)
    z = jnp.ones((1, 8, 2))
    q.init({"params": jax.random.key(0)}, z)
    preset = {
        "codewords": jnp.array([[1.0, 1.0], [5.0, 5.0], [-5.0, 0.0], [0.0, -5.0]]),
        "ema_sum": jnp.array([[2.0, 2.0], [5.0, 5.0], [-5.0, 0.0], [0.0, -5.0]]),
        "ema_count": jnp.array([2.0, 1.0, 1.0, 1.0]),
        "initialized": jnp.array(True),
    }
    (out, aux), updates = run(q, {"codebook": preset}, z)
    b = book(updates)
    np.testing.assert_allclose(b["ema_count"], [0.5 * 2 + 0.5 * 8, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(
        b["ema_sum"][0], 0.5 * np.array([2.0, 2.0]) + 0.5 * np.array([8.0, 8.0])
    )
    assert int(aux["dead_codes_reset"]) == 3  # counts 0.5 < 1
    np.testing.assert_array_equal(aux["codes"], 0)


def test_dead_code_reset_rule_threshold_and_period():
    """Codes below the threshold take candidate rows (row k for code k); stats are kept."""
    q = EMAQuantizer(num_codes=3, code_dim=1, mu=0.5, reset_threshold=1.0, reset_every=2)
    z = jnp.array([[[10.0], [11.0], [12.0]]])
    preset = {
        "codewords": jnp.array([[10.0], [50.0], [60.0]]),
        "ema_sum": jnp.array([[20.0], [50.0], [60.0]]),
        "ema_count": jnp.array([2.0, 1.0, 1.0]),
        "initialized": jnp.array(True),
    }
    _, upd_odd = run(q, {"codebook": preset}, z, step=1)  # not a reset step
    np.testing.assert_allclose(book(upd_odd)["codewords"][1:], [[50.0], [60.0]])
    _, upd = run(q, {"codebook": preset}, z, step=2)
    b = book(upd)
    # all three latents hit code 0: count 0.5*2 + 0.5*3 = 2.5, codes 1 and 2 fall to 0.5 -> reset
    np.testing.assert_allclose(b["ema_count"], [2.5, 0.5, 0.5])
    np.testing.assert_allclose(b["codewords"][0], (0.5 * 20 + 0.5 * 33) / 2.5, rtol=1e-6)
    np.testing.assert_allclose(b["codewords"][1:], [[11.0], [12.0]])  # rows 1 and 2 of the batch
    np.testing.assert_allclose(
        b["ema_sum"][1:], [[25.0], [30.0]]
    )  # T2M-GPT keeps the decayed stats


def test_float32_edge_single_hit_counts_as_alive():
    """0.99 * 1 + 0.01 * 1 rounds to exactly 1.0 in float32, so a once-hit code survives."""
    q = EMAQuantizer(num_codes=2, code_dim=1, mu=0.99)
    preset = {"codewords": jnp.array([[0.0], [100.0]]), "ema_sum": jnp.array([[0.0], [100.0]]),
              "ema_count": jnp.array([1.0, 1.0]), "initialized": jnp.array(True)}
    _, aux = run(q, {"codebook": preset}, jnp.array([[[0.0], [100.0]]]))[0]
    assert int(aux["dead_codes_reset"]) == 0


def test_straight_through_forward_is_code_gradient_is_identity():
    q = EMAQuantizer(num_codes=3, code_dim=2)
    preset = {
        "codewords": jnp.array([[0.0, 0.0], [1.0, 1.0], [-1.0, 2.0]]),
        "ema_sum": jnp.zeros((3, 2)),
        "ema_count": jnp.ones(3),
        "initialized": jnp.array(True),
    }
    z = jnp.array([[[0.9, 1.2], [-0.8, 1.5], [0.1, -0.1]]])
    out, aux = q.apply({"codebook": preset}, z, train=False)
    np.testing.assert_allclose(out[0], [[1.0, 1.0], [-1.0, 2.0], [0.0, 0.0]])
    w = jnp.arange(6.0).reshape(1, 3, 2)
    grad = jax.grad(lambda zz: jnp.sum(q.apply({"codebook": preset}, zz, train=False)[0] * w))(z)
    np.testing.assert_allclose(grad, w)
    commit = float(aux["commit_loss"])
    np.testing.assert_allclose(
        commit, np.mean((np.asarray(z[0]) - np.asarray(out[0])) ** 2), rtol=1e-6
    )


def test_eval_mode_leaves_codebook_unchanged_and_masks_exclude_padding():
    q = EMAQuantizer(num_codes=4, code_dim=2, mu=0.5)
    preset = {"codewords": jnp.eye(4, 2), "ema_sum": jnp.eye(4, 2), "ema_count": jnp.ones(4),
              "initialized": jnp.array(True)}
    z = jnp.array([[[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [50.0, 50.0]]])
    out, state = q.apply({"codebook": preset}, z, train=False, mutable=["codebook"])
    assert all(
        np.array_equal(np.asarray(state["codebook"][k]), np.asarray(v)) for k, v in preset.items()
    )
    _, upd = run(q, {"codebook": preset}, z, mask=jnp.array([[1, 1, 1, 0]], bool))
    np.testing.assert_allclose(book(upd)["ema_count"], [0.5 + 1.0, 0.5 + 0.5, 0.5, 0.5])


def test_perplexity_closed_forms():
    assert float(perplexity_from_counts(jnp.array([5.0, 0, 0, 0]))) == pytest.approx(1.0, rel=1e-4)
    assert float(perplexity_from_counts(jnp.ones(8))) == pytest.approx(8.0, rel=1e-4)
