"""Metrics against closed forms and an independent numpy reimplementation."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from bmocap_jax.evaluation import metrics

# ------------------------------------------------------------------------------------------ MPJPE


def test_mpjpe_by_hand():
    true = np.zeros((2, 3, 3), np.float32)  # T=2, J=3
    pred = true.copy()
    pred[0, 0] = [0.003, 0.004, 0.0]  # 5 mm
    pred[1, 2] = [0.0, 0.0, 0.012]  # 12 mm
    assert float(metrics.mpjpe(pred, true)) == pytest.approx((5 + 12) / 6, rel=1e-5)
    # Only frame 0 valid: (5 + 0 + 0) / 3.
    assert float(metrics.mpjpe(pred, true, mask=np.array([True, False]))) == pytest.approx(
        5 / 3, rel=1e-5
    )


def test_mpjpe_root_alignment_removes_translation():
    rng = np.random.default_rng(0)
    true = rng.normal(size=(4, 10, 22, 3)).astype(np.float32)
    pred = true + np.array([0.1, -0.2, 0.3], np.float32)  # a global shift of |.| = 0.374 m
    assert float(metrics.mpjpe(pred, true)) == pytest.approx(1000 * math.sqrt(0.14), rel=1e-4)
    assert float(metrics.mpjpe(pred, true, align="root")) == pytest.approx(0.0, abs=1e-3)


def test_mpjpe_mask_weights_frames_across_clips():
    true = np.zeros((2, 4, 1, 3), np.float32)
    pred = true.copy()
    pred[0, :, 0, 0] = 0.01  # clip 0: 10 mm on all 4 frames
    pred[1, :, 0, 0] = 0.04  # clip 1: 40 mm, but only 1 valid frame
    mask = np.array([[1, 1, 1, 1], [1, 0, 0, 0]], bool)
    assert float(metrics.mpjpe(pred, true, mask)) == pytest.approx((4 * 10 + 40) / 5, rel=1e-5)


# -------------------------------------------------------------------------------------------- FID


def test_fid_identical_is_zero_and_diagonal_closed_form():
    mu = np.array([0.5, -1.0, 2.0])
    s = np.diag([1.0, 4.0, 0.25])
    assert metrics.frechet_distance(mu, s, mu, s) == pytest.approx(0.0, abs=1e-9)
    mu2 = np.array([1.5, -1.0, 0.0])
    s2 = np.diag([9.0, 1.0, 0.25])
    # |dmu|^2 + sum (sqrt(a) - sqrt(b))^2 for commuting diagonal covariances.
    expected = (1.0 + 0.0 + 4.0) + ((1 - 3) ** 2 + (2 - 1) ** 2 + 0.0)
    assert metrics.frechet_distance(mu, s, mu2, s2) == pytest.approx(expected, rel=1e-9)


def test_fid_from_activations_uses_unbiased_covariance():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(50, 4))
    b = rng.normal(size=(60, 4)) * 2.0 + 1.0
    mu1, mu2 = a.mean(0), b.mean(0)
    s1 = (a - mu1).T @ (a - mu1) / (len(a) - 1)
    s2 = (b - mu2).T @ (b - mu2) / (len(b) - 1)
    # Independent: tr sqrt(S1 S2) from the eigenvalues of S1^1/2 S2 S1^1/2 (symmetric PSD).
    w, v = np.linalg.eigh(s1)
    r1 = v @ np.diag(np.sqrt(w)) @ v.T
    tr = np.sum(np.sqrt(np.clip(np.linalg.eigvalsh(r1 @ s2 @ r1), 0, None)))
    expected = np.sum((mu1 - mu2) ** 2) + np.trace(s1) + np.trace(s2) - 2 * tr
    assert metrics.fid(a, b) == pytest.approx(expected, rel=1e-8)
    assert metrics.fid(a, a) == pytest.approx(0.0, abs=1e-8)


def test_fid_singular_covariances_stay_finite():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(5, 16))  # N < D: rank-deficient covariances
    b = rng.normal(size=(5, 16))
    assert np.isfinite(metrics.fid(a, b))


# ---------------------------------------------------------------------------------- R-precision


def _numpy_r_precision(text, motion, batch_size, top_k):
    """Independent reference: loops, direct differences, full ranking."""
    n = (len(text) // batch_size) * batch_size
    hits = np.zeros(top_k)
    for s in range(0, n, batch_size):
        t, m = text[s : s + batch_size], motion[s : s + batch_size]
        for i in range(batch_size):
            d = np.sqrt(((t[i][None] - m) ** 2).sum(-1))
            rank = int(np.sum(d < d[i]))  # number of motions strictly closer than the match
            for k in range(top_k):
                hits[k] += rank <= k
    return hits / n


def test_r_precision_perfect_and_known_ranks():
    d = 8
    motion = np.eye(32, d * 4, dtype=np.float32) * 10.0
    assert metrics.r_precision(motion, motion, 32, 3).tolist() == [1.0, 1.0, 1.0]
    # Texts shifted by one: row i is nearest to motion i+1, the match is second nearest.
    text = motion.copy()
    for i in range(32):
        text[i] = 0.55 * motion[(i + 1) % 32] + 0.45 * motion[i]
    assert metrics.r_precision(text, motion, 32, 3).tolist() == [0.0, 1.0, 1.0]


def test_r_precision_matches_numpy_reference_and_drops_last():
    rng = np.random.default_rng(3)
    text = rng.normal(size=(100, 16)).astype(np.float32)
    motion = (text + rng.normal(scale=1.3, size=text.shape)).astype(np.float32)
    got = metrics.r_precision(text, motion, 32, 3)
    np.testing.assert_allclose(got, _numpy_r_precision(text, motion, 32, 3), atol=1e-12)
    # Shuffling by a key permutes pairs together: equal to the reference on the permuted order.
    key = jax.random.key(7)
    perm = np.asarray(jax.random.permutation(key, 100))
    np.testing.assert_allclose(
        metrics.r_precision(text, motion, 32, 3, key=key),
        _numpy_r_precision(text[perm], motion[perm], 32, 3),
        atol=1e-12,
    )
    with pytest.raises(ValueError):
        metrics.r_precision(text[:10], motion[:10], 32)


def test_mm_dist_matches_numpy():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(64, 5)), rng.normal(size=(64, 5))
    assert metrics.mm_dist(a, b) == pytest.approx(
        np.mean([np.linalg.norm(x - y) for x, y in zip(a, b)])
    )


# ------------------------------------------------------------------------ diversity, MM, CI, codes


def test_diversity_of_simplex_vertices_is_exact():
    # 400 points, each at one of the 4 vertices of a regular simplex (scaled so edges are 2):
    # pairs of distinct points are 2 apart, pairs on the same vertex 0 apart.
    verts = np.eye(4) * math.sqrt(2.0)
    pts = np.repeat(verts, 100, axis=0)
    key = jax.random.key(0)
    val = metrics.diversity(pts, 300, key)
    k1, k2 = jax.random.split(key)
    first = np.asarray(jax.random.choice(k1, 400, (300,), replace=False))
    second = np.asarray(jax.random.choice(k2, 400, (300,), replace=False))
    expected = 2.0 * np.mean(first // 100 != second // 100)
    assert val == pytest.approx(expected, rel=1e-6)
    # Points on a circle of radius 1, all the same point but antipodes: distance exactly 2.
    circle = (
        np.stack([np.ones(301), np.zeros(301)], 1)
        * np.where(np.arange(301) % 2 == 0, 1, -1)[:, None]
    )
    first = np.asarray(jax.random.choice(k1, 301, (300,), replace=False))
    second = np.asarray(jax.random.choice(k2, 301, (300,), replace=False))
    assert metrics.diversity(circle, 300, key) == pytest.approx(
        2.0 * np.mean(first % 2 != second % 2), rel=1e-6
    )


def test_diversity_uses_100_pairs_for_small_sets():
    pts = np.arange(250, dtype=np.float32)[:, None]
    key = jax.random.key(1)
    k1, k2 = jax.random.split(key)
    first = np.asarray(jax.random.choice(k1, 250, (100,), replace=False))
    second = np.asarray(jax.random.choice(k2, 250, (100,), replace=False))
    assert metrics.diversity(pts, 300, key) == pytest.approx(
        np.mean(np.abs(first - second)), rel=1e-6
    )
    with pytest.raises(ValueError):
        metrics.diversity(pts[:50], 300, key)


def test_multimodality_closed_form():
    # Text j has samples r * (j + 1) along one axis: |first - second| * (j + 1).
    n_texts, r = 3, 12
    emb = np.zeros((n_texts, r, 2), np.float32)
    for j in range(n_texts):
        emb[j, :, 0] = np.arange(r) * (j + 1)
    key = jax.random.key(2)
    k1, k2 = jax.random.split(key)
    first = np.asarray(jax.random.choice(k1, r, (10,), replace=False))
    second = np.asarray(jax.random.choice(k2, r, (10,), replace=False))
    expected = np.mean(np.abs(first - second)) * np.mean([1, 2, 3])
    assert metrics.multimodality(emb, 10, key) == pytest.approx(expected, rel=1e-6)


def test_mean_ci_formula():
    vals = np.array([1.0, 2.0, 3.0, 4.0])
    mean, ci, std = metrics.mean_ci(vals)
    assert mean == 2.5
    assert std == pytest.approx(math.sqrt(1.25))  # population std (ddof 0)
    assert ci == pytest.approx(1.96 * math.sqrt(1.25) / 2.0)


def test_codebook_utilization_and_perplexity():
    codes = np.array([[0, 0, 1, 1], [2, 2, 3, 3]])
    assert metrics.codebook_utilization(codes, 8) == pytest.approx(0.5)
    assert metrics.perplexity(codes, 8) == pytest.approx(4.0, rel=1e-6)  # uniform over 4 codes
    assert metrics.perplexity(np.zeros(10, int), 8) == pytest.approx(1.0)
    mask = np.array([[1, 1, 1, 1], [0, 0, 0, 0]], bool)
    assert metrics.codebook_utilization(codes, 8, mask) == pytest.approx(0.25)
    p = np.array([0.5, 0.25, 0.25])
    assert metrics.perplexity([0, 0, 1, 2], 3) == pytest.approx(
        math.exp(-(p * np.log(p)).sum()), rel=1e-6
    )
