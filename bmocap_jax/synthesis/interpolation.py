"""Pose-to-motion conversion: pair a group's poses by halves, then IK -> SLERP -> FK over 65 frames
with the root fixed at the first pose. See docs/synthesis.md#from-poses-to-motions-interpolation.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.skeleton import bones
from bmocap_jax.skeleton import kinematics as kin
from bmocap_jax.skeleton import rotations as rot
from bmocap_jax.skeleton import topology as topo

Array = jax.Array
NUM_FRAMES = 65


def pair_by_halves(n: int) -> np.ndarray:
    """(ceil(n/2), 2) int index pairs (i, j): first half with second half in order, the second
    half padded with pose 0 when n is odd. n = 0 gives an empty (0, 2) array."""
    half = (n + 1) // 2
    first = np.arange(half)
    second = np.concatenate([np.arange(half, n), np.zeros(half - (n - half), np.int64)])
    return np.stack([first, second], axis=1).astype(np.int64)


def pairs_for_groups(groups) -> np.ndarray:
    """(P, 2) global index pairs: `pair_by_halves` within each group (sorted group ids; poses
    keep their order inside a group)."""
    groups = np.asarray(groups)
    out = []
    for g in np.unique(groups):
        idx = np.flatnonzero(groups == g)
        out.append(idx[pair_by_halves(len(idx))])
    return np.concatenate(out) if out else np.zeros((0, 2), np.int64)


def root_rotation(joints: Array) -> Array:
    """(..., 22, 3) -> (..., 4): the heading rotation used as the IK root rotation."""
    return bones.heading_quat(joints)


def pose_rotations(joints: Array, hierarchical: bool = False) -> Array:
    """(..., 22, 3) -> (..., 22, 4) local quaternions (entry 0 = root rotation)."""
    return kin.inverse_kinematics(
        joints, root_rotation(joints), topo.rotation_parents(hierarchical)
    )


def _interpolate_one(
    q0: Array, q1: Array, start: Array, num_frames: int, hierarchical: bool
) -> Array:
    """Local rotations (22, 4) of both poses and the start pose -> (num_frames, 22, 3)."""
    t = jnp.linspace(0.0, 1.0, num_frames, dtype=start.dtype)
    q = rot.slerp(
        jnp.broadcast_to(q0, (num_frames,) + q0.shape),
        jnp.broadcast_to(q1, (num_frames,) + q1.shape),
        jnp.broadcast_to(t[:, None], (num_frames, topo.NUM_JOINTS)),
    )
    lengths = kin.bone_lengths(start)
    offsets = jnp.asarray(topo.RAW_OFFSETS, start.dtype) * lengths[:, None]
    root = jnp.broadcast_to(start[0], (num_frames, 3))
    # FK with matrices: the same rotations, a much smaller compiled program than quaternion FK.
    return kin.forward_kinematics_matrices(
        rot.quat_to_matrix(q), root, offsets, topo.rotation_parents(hierarchical)
    )


@partial(jax.jit, static_argnames=("num_frames", "hierarchical"))
def interpolate_block(start: Array, end: Array, num_frames: int, hierarchical: bool) -> Array:
    """`interpolate_pairs` without the padding: (P, 22, 3) pairs -> (P, num_frames, 22, 3), for
    callers that fix P themselves (and may call it inside their own jitted program)."""
    p = start.shape[0]
    q = jax.vmap(partial(pose_rotations, hierarchical=hierarchical))(jnp.concatenate([start, end]))
    fn = partial(_interpolate_one, num_frames=num_frames, hierarchical=hierarchical)
    return jax.vmap(fn)(q[:p], q[p:], start)


def interpolate_pairs(
    start: Array, end: Array, num_frames: int = NUM_FRAMES, hierarchical: bool = False
) -> Array:
    """(P, 22, 3) start and end poses -> (P, num_frames, 22, 3) motions (jitted, vmapped over
    pairs; P is padded to a power of two >= 64 so that few sizes are compiled)."""
    start = jnp.asarray(start, jnp.float32)
    end = jnp.asarray(end, jnp.float32)
    p = start.shape[0]
    size = max(64, 1 << max(0, (p - 1).bit_length()))
    if p == 0:
        return jnp.zeros((0, num_frames, topo.NUM_JOINTS, 3), jnp.float32)
    if size > p:
        pad = lambda x: jnp.concatenate([x, jnp.broadcast_to(x[:1], (size - p,) + x.shape[1:])])
        start, end = pad(start), pad(end)
    return interpolate_block(start, end, num_frames, hierarchical)[:p]


@jax.jit
def ground_each_frame(motions: Array) -> Array:
    """(..., T, 22, 3) -> the same motions shifted along y, frame by frame, so that each frame's
    lowest joint is at y = 0 (the floor of the evolved poses and of the encoded clips)."""
    lowest = jnp.min(motions[..., 1], axis=-1)  # (..., T)
    return motions.at[..., 1].add(-lowest[..., None])


def limit_stance_slide(motions: Array, max_speed: float, fps: float = topo.FPS) -> Array:
    """(..., T, 22, 3) -> the same motions translated in x/z, frame by frame, so that the foot
    joint lowest at frame t (the stance joint, of `topo.FOOT_JOINTS`) moves at most `max_speed`
    m/s horizontally from t to t + 1. The excess of its step is subtracted from every later
    frame: a trajectory that would make the stance foot skate is held back by it, one that
    keeps it planted is left alone."""
    feet = motions[..., list(topo.FOOT_JOINTS), :]  # (..., T, 4, 3)
    stance = jnp.argmin(feet[..., :-1, :, 1], axis=-1)  # (..., T-1)
    step = feet[..., 1:, :, :] - feet[..., :-1, :, :]
    slide = jnp.take_along_axis(step, stance[..., None, None], axis=-2)[..., 0, :]
    slide = slide * jnp.array([1.0, 0.0, 1.0], motions.dtype)  # (..., T-1, 3), horizontal
    length = jnp.linalg.norm(slide, axis=-1, keepdims=True)
    limit = max_speed / fps
    excess = slide * (jnp.maximum(length - limit, 0.0) / jnp.maximum(length, 1e-12))
    shift = jnp.cumsum(excess, axis=-2)
    shift = jnp.concatenate([jnp.zeros_like(shift[..., :1, :]), shift], axis=-2)  # (..., T, 3)
    return motions - shift[..., None, :]


def interpolate_poses(poses, groups=None, num_frames: int = NUM_FRAMES, hierarchical: bool = False):
    """(N, 22, 3) poses (optionally grouped) -> ((P, num_frames, 22, 3) motions, (P, 2) pairs)."""
    poses = np.asarray(poses, np.float32)
    groups = np.zeros(poses.shape[0], np.int64) if groups is None else np.asarray(groups)
    pairs = pairs_for_groups(groups)
    if len(pairs) == 0:
        return np.zeros((0, num_frames, topo.NUM_JOINTS, 3), np.float32), pairs
    motions = interpolate_pairs(
        poses[pairs[:, 0]], poses[pairs[:, 1]], num_frames=num_frames, hierarchical=hierarchical
    )
    return np.asarray(motions), pairs
