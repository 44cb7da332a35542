"""Motion metrics of the paper and of the HumanML3D protocol (Guo et al., T2M-GPT): MPJPE, FID,
R-precision, MM-Dist, Diversity, MultiModality, 95% intervals and codebook use. Randomness takes
explicit typed keys; definitions and deviations from the reference: docs/evaluation.md ("Metrics").
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

Array = jax.Array

# --------------------------------------------------------------------------------------------
# Reconstruction


@functools.partial(jax.jit, static_argnames="align")
def mpjpe(
    pred_joints: Array, true_joints: Array, mask: Array | None = None, align: str | None = None
) -> Array:
    """Mean per-joint position error in millimetres.

    pred_joints, true_joints: (..., T, J, 3) in metres; mask: (..., T) bool of valid frames
    (all valid by default). The mean runs over every valid frame of every clip and every joint
    (clips weigh by their number of valid frames). `align=None` (the paper's definition) compares
    global positions as they are; `align="root"` first subtracts each frame's root joint (index
    0) from both, measuring the pose without the trajectory.
    """
    pred = jnp.asarray(pred_joints, jnp.float32)
    true = jnp.asarray(true_joints, jnp.float32)
    if align == "root":
        pred = pred - pred[..., :1, :]
        true = true - true[..., :1, :]
    elif align is not None:
        raise ValueError(f"align must be None or 'root', got {align!r}")
    err = jnp.linalg.norm(pred - true, axis=-1)  # (..., T, J)
    if mask is None:
        return jnp.mean(err) * 1000.0
    m = jnp.asarray(mask, jnp.float32)[..., None]
    total = jnp.sum(err * m)
    count = jnp.sum(m) * err.shape[-1]
    return total / jnp.maximum(count, 1.0) * 1000.0


# --------------------------------------------------------------------------------------------
# Fréchet distance (host numpy/scipy)


def activation_statistics(acts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (D,) and unbiased covariance (D, D) of activations (N, D), in float64."""
    acts = np.asarray(acts, np.float64)
    if acts.ndim != 2 or acts.shape[0] < 2:
        raise ValueError(f"activations must be (N >= 2, D), got {acts.shape}")
    return acts.mean(axis=0), np.cov(acts, rowvar=False)


def frechet_distance(mu1, sigma1, mu2, sigma2, eps: float = 1e-6) -> float:
    """|mu1 - mu2|^2 + tr(S1) + tr(S2) - 2 tr sqrt(S1 S2) between two Gaussians."""
    mu1, mu2 = (
        np.atleast_1d(np.asarray(mu1, np.float64)),
        np.atleast_1d(np.asarray(mu2, np.float64)),
    )
    sigma1, sigma2 = (
        np.atleast_2d(np.asarray(sigma1, np.float64)),
        np.atleast_2d(np.asarray(sigma2, np.float64)),
    )
    if (
        mu1.shape != mu2.shape
        or sigma1.shape != sigma2.shape
        or sigma1.shape != (mu1.size, mu1.size)
    ):
        raise ValueError(
            f"shape mismatch: mu {mu1.shape}/{mu2.shape}, sigma {sigma1.shape}/{sigma2.shape}"
        )
    diff = mu1 - mu2
    covmean = scipy.linalg.sqrtm(sigma1 @ sigma2)
    if not np.isfinite(covmean).all():
        offset = np.eye(sigma1.shape[0]) * eps
        covmean = scipy.linalg.sqrtm((sigma1 + offset) @ (sigma2 + offset))
    if np.iscomplexobj(covmean):
        if not np.allclose(np.diagonal(covmean).imag, 0, atol=1e-3):
            raise ValueError(
                f"imaginary component {np.max(np.abs(covmean.imag)):.3g} in sqrtm(S1 S2)"
            )
        covmean = covmean.real
    return float(diff @ diff + np.trace(sigma1) + np.trace(sigma2) - 2.0 * np.trace(covmean))


def fid(acts_a, acts_b) -> float:
    """Fréchet distance between Gaussians fitted to two activation sets (N, D) and (M, D)."""
    mu1, s1 = activation_statistics(acts_a)
    mu2, s2 = activation_statistics(acts_b)
    return frechet_distance(mu1, s1, mu2, s2)


# --------------------------------------------------------------------------------------------
# Retrieval


def euclidean_distance_matrix(a: Array, b: Array) -> Array:
    """(N, D), (M, D) -> (N, M) distances, sqrt(max(0, |a|^2 + |b|^2 - 2 a.b))."""
    a = jnp.asarray(a, jnp.float32)
    b = jnp.asarray(b, jnp.float32)
    sq = jnp.sum(a**2, axis=1, keepdims=True) + jnp.sum(b**2, axis=1)[None, :] - 2.0 * (a @ b.T)
    return jnp.sqrt(jnp.maximum(sq, 0.0))


@functools.partial(jax.jit, static_argnames=("top_k",))
def _batch_hits(text: Array, motion: Array, top_k: int) -> Array:
    """(nb, B, D) batches -> (top_k,) hit counts: row i hits at k when column i is among its k
    nearest."""

    def one(t, m):
        d = euclidean_distance_matrix(t, m)
        order = jnp.argsort(d, axis=1)[:, :top_k]  # stable: ties keep the lower index first
        own = order == jnp.arange(t.shape[0])[:, None]
        return jnp.sum(jnp.cumsum(own, axis=1) > 0, axis=0)

    return jnp.sum(jax.vmap(one)(text, motion), axis=0)


def _batched(x: Array, batch_size: int, key: Array | None) -> Array:
    n = x.shape[0]
    if key is not None:
        x = x[jax.random.permutation(key, n)]
    nb = n // batch_size
    if nb == 0:
        raise ValueError(f"need at least one full batch of {batch_size}, got {n} samples")
    return x[: nb * batch_size].reshape(nb, batch_size, x.shape[-1])


def r_precision(
    text_emb, motion_emb, batch_size: int = 32, top_k: int = 3, key: Array | None = None
) -> np.ndarray:
    """Top-1..Top-k retrieval accuracy of motions against their texts, as fractions (top_k,).

    Pairs (text_emb[i], motion_emb[i]) match. They are cut into batches of `batch_size` (in the
    given order, or shuffled by `key`; the last partial batch is dropped). In each batch, row i of
    the text-by-motion distance matrix is a hit at k when motion i is among its k nearest.
    """
    text_emb = jnp.asarray(text_emb, jnp.float32)
    motion_emb = jnp.asarray(motion_emb, jnp.float32)
    if text_emb.shape != motion_emb.shape or text_emb.ndim != 2:
        raise ValueError(
            "text and motion embeddings must be equal (N, D), "
            f"got {text_emb.shape}, {motion_emb.shape}"
        )
    both = jnp.concatenate([text_emb, motion_emb], axis=1)
    batches = _batched(both, batch_size, key)
    d = text_emb.shape[1]
    hits = _batch_hits(batches[..., :d], batches[..., d:], top_k)
    return np.asarray(hits, np.float64) / (batches.shape[0] * batch_size)


def mm_dist(text_emb, motion_emb) -> float:
    """Mean Euclidean distance between matching text and motion embeddings (N, D)."""
    text_emb = np.asarray(text_emb, np.float64)
    motion_emb = np.asarray(motion_emb, np.float64)
    if text_emb.shape != motion_emb.shape:
        raise ValueError(f"shapes differ: {text_emb.shape} vs {motion_emb.shape}")
    return float(np.mean(np.linalg.norm(text_emb - motion_emb, axis=-1)))


# --------------------------------------------------------------------------------------------
# Diversity and multimodality


def diversity(emb, n_pairs: int = 300, key: Array | None = None, small_n_pairs: int = 100) -> float:
    """Mean distance between `n_pairs` random pairs of embeddings (N, D).

    Two index sets are drawn independently, each without replacement, and paired in order. As the
    reference, `small_n_pairs` (100) pairs are used when N <= n_pairs; N must exceed the count.
    """
    if key is None:
        raise ValueError("diversity needs an explicit PRNG key")
    emb = jnp.asarray(emb, jnp.float32)
    n = emb.shape[0]
    times = n_pairs if n > n_pairs else small_n_pairs
    if n <= times:
        raise ValueError(f"diversity with {times} pairs needs more than {times} samples, got {n}")
    k1, k2 = jax.random.split(key)
    first = jax.random.choice(k1, n, (times,), replace=False)
    second = jax.random.choice(k2, n, (times,), replace=False)
    return float(jnp.mean(jnp.linalg.norm(emb[first] - emb[second], axis=-1)))


def multimodality(emb_per_text, n_pairs: int = 10, key: Array | None = None) -> float:
    """Mean distance between paired samples of the same text; emb_per_text (N_texts, R, D).

    `n_pairs` "first" and `n_pairs` "second" sample indices are drawn among the R (each without
    replacement, shared by all texts) and paired in order.
    """
    if key is None:
        raise ValueError("multimodality needs an explicit PRNG key")
    emb = jnp.asarray(emb_per_text, jnp.float32)
    if emb.ndim != 3:
        raise ValueError(f"emb_per_text must be (N_texts, R, D), got {emb.shape}")
    r = emb.shape[1]
    if r < n_pairs:
        raise ValueError(
            f"multimodality with {n_pairs} pairs needs at least {n_pairs} samples per text, got {r}"
        )
    k1, k2 = jax.random.split(key)
    first = jax.random.choice(k1, r, (n_pairs,), replace=False)
    second = jax.random.choice(k2, r, (n_pairs,), replace=False)
    return float(jnp.mean(jnp.linalg.norm(emb[:, first] - emb[:, second], axis=-1)))


# --------------------------------------------------------------------------------------------
# Repeats


def mean_ci(values) -> tuple[float, float, float]:
    """(mean, 95% half-width 1.96 std / sqrt(n), std) with the population std (ddof 0)."""
    v = np.asarray(values, np.float64).ravel()
    if v.size == 0:
        raise ValueError("mean_ci of no values")
    std = float(v.std())
    return float(v.mean()), 1.96 * std / math.sqrt(v.size), std


# --------------------------------------------------------------------------------------------
# Codebook


def code_histogram(codes, num_codes: int, mask=None) -> Array:
    """Counts (num_codes,) of integer codes (any shape), optionally only where mask is true."""
    codes = jnp.asarray(codes).reshape(-1)
    weights = None if mask is None else jnp.asarray(mask, jnp.float32).reshape(-1)
    return jnp.bincount(codes, weights=weights, length=num_codes)


def codebook_utilization(codes, num_codes: int, mask=None) -> float:
    """Fraction of the codebook used at least once."""
    counts = code_histogram(codes, num_codes, mask)
    return float(jnp.mean(counts > 0))


def perplexity(codes, num_codes: int, mask=None) -> float:
    """exp(entropy) of the code usage distribution: 1 for one code, num_codes for uniform use."""
    counts = code_histogram(codes, num_codes, mask)
    p = counts / jnp.maximum(jnp.sum(counts), 1.0)
    entropy = -jnp.sum(jnp.where(p > 0, p * jnp.log(jnp.where(p > 0, p, 1.0)), 0.0))
    return float(jnp.exp(entropy))
