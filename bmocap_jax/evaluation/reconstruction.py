"""Reconstruction errors of a tokenizer, each named for what it measures (docs/tokenizer.md,
"MPJPE"). Pure jnp on 263-dim features; clips are rows of a padded batch with a frame mask.

- `mpjpe_global_mm`: joints decoded from each feature sequence as it is, compared in world
  coordinates (the paper's Motion-X++ number: the integrated root drift of a clip counts);
- `mpjpe_root_aligned_mm`: each frame's root joint subtracted first (MoMask's: the pose alone);
- `mpjpe_true_root_mm`: the reconstruction with the ground-truth root channels [0:4] (yaw rate,
  planar velocity, height) put back before decoding: the body's error on the true trajectory;
- `root_fde_mm`: the distance between reconstructed and true root joint at the last valid
  frame (the final displacement error of the trajectory).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from bmocap_jax.evaluation import metrics
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.features.humanml3d import LAYOUT

Array = jax.Array

ERROR_NAMES = ("mpjpe_global_mm", "mpjpe_root_aligned_mm", "mpjpe_true_root_mm", "root_fde_mm")


def with_true_root(pred_features: Array, true_features: Array) -> Array:
    return pred_features.at[..., LAYOUT.root].set(true_features[..., LAYOUT.root])


def _last_valid(joints: Array, mask: Array) -> Array:
    """(T, J, 3) joints at the last valid frame of the (T,) mask -> (J, 3)."""
    last = jnp.maximum(jnp.sum(mask.astype(jnp.int32)) - 1, 0)
    return joints[last]


@jax.jit
def clip_errors(pred_features: Array, true_features: Array, mask: Array) -> dict[str, Array]:
    """Per-clip errors (B,) in mm of unnormalised features (B, T, 263) with a (B, T) mask of valid
    frames (the valid frames of a clip come first)."""
    pred = codec.decode(pred_features, mask)
    true = codec.decode(true_features, mask)
    true_root = codec.decode(with_true_root(pred_features, true_features), mask)
    per_clip = jax.vmap(metrics.mpjpe)
    aligned = jax.vmap(lambda p, t, m: metrics.mpjpe(p, t, m, align="root"))
    end_pred = jax.vmap(_last_valid)(pred, mask)[:, 0]
    end_true = jax.vmap(_last_valid)(true, mask)[:, 0]
    return {
        "mpjpe_global_mm": per_clip(pred, true, mask),
        "mpjpe_root_aligned_mm": aligned(pred, true, mask),
        "mpjpe_true_root_mm": per_clip(true_root, true, mask),
        "root_fde_mm": jnp.linalg.norm(end_pred - end_true, axis=-1) * 1000.0,
    }
