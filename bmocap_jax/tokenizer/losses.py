"""VQ-VAE training loss: smooth-L1 reconstruction + alpha x joint-position term + beta x commitment.

The joint-position term is on the ric slice (features 4:67, root-relative joint positions),
which is what T2M-GPT's "velocity" loss actually covers. Each window can carry a weight (per
data source, e.g. real vs synthetic); losses are weighted means over windows.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from bmocap_jax.features.humanml3d import LAYOUT

Array = jax.Array


def smooth_l1(pred: Array, target: Array, beta: float = 1.0) -> Array:
    """Elementwise torch.nn.SmoothL1Loss (Huber with threshold beta), no reduction."""
    diff = jnp.abs(pred - target)
    return jnp.where(diff < beta, 0.5 * diff**2 / beta, diff - 0.5 * beta)


def l2(pred: Array, target: Array) -> Array:
    return (pred - target) ** 2


RECONSTRUCTION = {"l1_smooth": smooth_l1, "l2": l2, "l1": lambda p, t: jnp.abs(p - t)}


def per_window(err: Array, mask: Array | None) -> Array:
    """Mean of (B, T, D) errors over valid frames and dims -> (B,)."""
    if mask is None:
        return jnp.mean(err, axis=(1, 2))
    m = mask[..., None].astype(err.dtype)
    return jnp.sum(err * m, axis=(1, 2)) / jnp.maximum(jnp.sum(m, axis=(1, 2)) * err.shape[-1], 1.0)


def weighted_mean(values: Array, weights: Array) -> Array:
    return jnp.sum(values * weights) / jnp.maximum(jnp.sum(weights), 1e-12)


WEIGHTINGS = ("reconstruction", "all", "latents", "balanced")


def _mean_one(w: Array) -> Array:
    return w * (w.shape[0] / jnp.maximum(jnp.sum(w), 1e-12))


def balanced_weights(source: Array) -> Array:
    """(B,) weights that give each source present in the batch the same total share, with mean
    1: a window of source s weighs B / (S * n_s), S = sources present, n_s = windows of s."""
    is_syn = (source == 1).astype(jnp.float32)
    n_syn = jnp.sum(is_syn)
    n_real = source.shape[0] - n_syn
    present = (n_syn > 0).astype(jnp.float32) + (n_real > 0).astype(jnp.float32)
    share = source.shape[0] / jnp.maximum(present, 1.0)
    return jnp.where(is_syn > 0, share / jnp.maximum(n_syn, 1.0), share / jnp.maximum(n_real, 1.0))


def source_weights(
    source: Array, weighting: str, real_weight: float, synthetic_weight: float
) -> tuple[Array, Array | None]:
    """Per-window weights of the reconstruction terms (B,) and of the quantizer's latents (B,)
    or None (every latent counts once), from the windows' source (0 real, 1 synthetic).

    'reconstruction': real/synthetic_weight scale the reconstruction terms only;
    'all': they also scale the commitment loss and the EMA statistics;
    'latents': they scale the commitment and EMA only (the reconstruction weighs every window
    the same); 'balanced': each source present gets half of every term, whatever the ratio.
    Latent weights are rescaled to mean 1, so EMA counts keep their meaning (hits per step)."""
    per_source = jnp.where(source == 1, synthetic_weight, real_weight).astype(jnp.float32)
    ones = jnp.ones_like(per_source)
    if weighting == "reconstruction":
        return per_source, None
    if weighting == "all":
        return per_source, _mean_one(per_source)
    if weighting == "latents":
        return ones, _mean_one(per_source)
    if weighting == "balanced":
        w = balanced_weights(source)
        return w, w
    raise ValueError(f"loss.weighting must be one of {WEIGHTINGS}, got {weighting!r}")


def vq_loss(
    recon: Array,
    target: Array,
    commit_loss: Array,
    *,
    alpha: float = 0.5,
    beta: float = 0.02,
    kind: str = "l1_smooth",
    window_weights: Array | None = None,
    mask: Array | None = None,
) -> tuple[Array, dict]:
    """Total loss and its parts; `window_weights` (B,) defaults to equal weights."""
    fn = RECONSTRUCTION[kind]
    rec_w = per_window(fn(recon, target), mask)
    pos_w = per_window(fn(recon[..., LAYOUT.ric], target[..., LAYOUT.ric]), mask)
    w = jnp.ones_like(rec_w) if window_weights is None else window_weights
    rec = weighted_mean(rec_w, w)
    pos = weighted_mean(pos_w, w)
    total = rec + alpha * pos + beta * commit_loss
    return total, {
        "loss": total,
        "recon_loss": rec,
        "position_loss": pos,
        "commit_loss": commit_loss,
        "recon_per_window": rec_w,
    }
