"""BVH channels to motion: local rotations and translations, resampling, joint positions.

Positions come from `kinematics.tree_forward_kinematics`; heavy per-row jnp calls run on rows
padded to a few bucket sizes so that jit compiles stay few.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.data.bvh.format import AXIS_LETTERS, Bvh, check_bvh
from bmocap_jax.data.bvh.limits import (
    DEFAULT_LIMITS,
    BvhLimits,
    check_count,
    exceeded,
    positive_finite,
)
from bmocap_jax.skeleton import kinematics as kin
from bmocap_jax.skeleton import rotations as rot
from bmocap_jax.skeleton import topology as topo

TARGET_FPS = float(topo.FPS)


def bucket(n: int, minimum: int = 1024) -> int:
    """Next power of two >= n (at least `minimum`): padded sizes keep jit compilations few."""
    return max(minimum, 1 << max(0, int(n - 1).bit_length()))


def padded_call(fn, x: np.ndarray, fill: np.ndarray) -> np.ndarray:
    """Apply a jitted per-row function to rows (N, k) padded to a bucket size; float64 out."""
    n = x.shape[0]
    padded = np.broadcast_to(fill, (bucket(n),) + x.shape[1:]).copy()
    padded[:n] = x
    out = fn(jnp.asarray(padded, jnp.float32))
    return np.asarray(out, np.float64)[:n]


@partial(jax.jit, static_argnames=("order",))
def _euler_to_quat(angles: jax.Array, order: str) -> jax.Array:
    return rot.euler_to_quat(angles, order)


_slerp = jax.jit(rot.slerp)


@partial(jax.jit, static_argnames=("parents",))
def _joint_positions(quats: jax.Array, trans: jax.Array, parents: tuple[int, ...]) -> jax.Array:
    # A BVH joint's rotation turns its children: each bone takes its parent joint's rotation.
    parent_idx = np.array([max(p, 0) for p in parents])
    bones = quats[:, parent_idx].at[:, 0].set(rot.identity_quat((), quats.dtype))
    return kin.tree_forward_kinematics(bones, trans, parents)


def local_rotations(bvh: Bvh) -> np.ndarray:
    """(F, J, 4) local quaternions (w, x, y, z) from the rotation channels (identity where none).

    Joints sharing a rotation order are converted in one `rotations.euler_to_quat` call; missing
    axes (joints with fewer than three rotation channels) get angle 0, appended after the listed
    ones, which leaves the product of the listed rotations unchanged.
    """
    num_frames, num_joints = bvh.num_frames, len(bvh.joints)
    quats = np.zeros((num_frames, num_joints, 4), np.float64)
    quats[..., 0] = 1.0
    by_order: dict[str, list[tuple[int, list[int]]]] = {}
    for j, joint in enumerate(bvh.joints):
        order = joint.rotation_order
        if not order:
            continue
        cols = [
            joint.channel_start + i
            for i, c in enumerate(joint.channels)
            if c.lower().endswith("rotation")
        ]
        full = order + "".join(a for a in AXIS_LETTERS if a not in order)
        by_order.setdefault(full, []).append((j, cols + [-1] * (3 - len(cols))))
    for order, items in by_order.items():
        idx = np.array([cols for _, cols in items])  # (n, 3), -1 = missing axis
        angles = np.where(idx >= 0, bvh.motion[:, np.maximum(idx, 0)], 0.0)  # (F, n, 3)
        flat = np.deg2rad(angles).reshape(-1, 3)
        q = padded_call(partial(_euler_to_quat, order=order), flat, np.zeros(3))
        quats[:, [j for j, _ in items]] = q.reshape(angles.shape[:2] + (4,))
    return quats


def local_translations(bvh: Bvh, positions: str = "replace") -> np.ndarray:
    """(F, J, 3) local translations: OFFSETs, position channels replacing (or added to) them."""
    if positions not in ("replace", "add"):
        raise ValueError(f"positions must be 'replace' or 'add', got {positions!r}")
    trans = np.broadcast_to(bvh.offsets, (bvh.num_frames, len(bvh.joints), 3)).copy()
    for j, joint in enumerate(bvh.joints):
        for i, c in enumerate(joint.channels):
            if c.lower().endswith("position"):
                axis = AXIS_LETTERS.index(c[0].lower())
                value = bvh.motion[:, joint.channel_start + i]
                trans[:, j, axis] = value if positions == "replace" else trans[:, j, axis] + value
    return trans


def resample_count(num_frames: int, src_fps: float, dst_fps: float) -> float:
    """How many output frames `resample_times` gives (inf when that overflows), unallocated."""
    src = positive_finite(src_fps, "source fps")
    dst = positive_finite(dst_fps, "fps")
    raw = (max(num_frames, 1) - 1) / src * dst + 1e-6
    return float(math.floor(raw) + 1) if math.isfinite(raw) else math.inf


def resample_times(
    num_frames: int,
    src_fps: float,
    dst_fps: float,
    *,
    max_frames: int | None = None,
    where: str = "motion",
) -> np.ndarray:
    """Source-frame coordinates (fractional) of the output frames k / dst_fps within the clip.

    With `max_frames`, more output frames than that raise DataError naming `where`; the count
    is checked before the array is made.
    """
    count = resample_count(num_frames, src_fps, dst_fps)
    if max_frames is not None and not count <= max_frames:
        raise exceeded(
            where,
            f"the frame count after resampling {num_frames} frames from {src_fps:g} to "
            f"{dst_fps:g} fps",
            int(count) if count < 1e15 else count,
            "max_frames",
            max_frames,
        )
    return np.arange(int(count)) * (src_fps / dst_fps)


def resample(
    quats: np.ndarray,
    trans: np.ndarray,
    src_fps: float,
    dst_fps: float = TARGET_FPS,
    *,
    max_frames: int | None = None,
    where: str = "motion",
):
    """Resample local rotations by SLERP and translations linearly to `dst_fps`.

    quats (F, J, 4), trans (F, J, 3) -> (T, J, 4), (T, J, 3). When the ratio is an integer this
    picks every n-th frame exactly (the HumanML3D stride). `max_frames`: see `resample_times`.
    """
    num_frames = quats.shape[0]
    pos = resample_times(num_frames, src_fps, dst_fps, max_frames=max_frames, where=where)
    lo = np.clip(np.floor(pos + 1e-9).astype(int), 0, num_frames - 1)
    hi = np.minimum(lo + 1, num_frames - 1)
    frac = np.clip(pos - lo, 0.0, 1.0)
    frac = np.where(frac < 1e-9, 0.0, frac)
    if not frac.any():
        return quats[lo], trans[lo]
    num_joints = quats.shape[1]
    t = np.broadcast_to(frac[:, None, None], (len(pos), num_joints, 1))
    rows = np.concatenate([quats[lo], quats[hi], t], axis=-1).reshape(-1, 9)
    ident = np.array([1.0, 0, 0, 0, 1.0, 0, 0, 0, 0])
    q = padded_call(lambda r: _slerp(r[:, 0:4], r[:, 4:8], r[:, 8]), rows, ident).reshape(
        quats[lo].shape
    )
    q = np.where(frac[:, None, None] == 0.0, quats[lo], q)
    tr = trans[lo] + frac[:, None, None] * (trans[hi] - trans[lo])
    return q, tr


def check_output_frames(bvh: Bvh, fps: float | None, limits: BvhLimits | None = None) -> int:
    """Frames `bvh` gives at `fps` (None: the file's rate), checked against `limits` (frames,
    and frames x nodes) before any array is made; raises DataError naming the file."""
    limits = limits or DEFAULT_LIMITS
    if fps is None or abs(fps - bvh.fps) <= 1e-6:
        count, what = float(bvh.num_frames), f"the frame count at the file's {bvh.fps:g} fps"
    else:
        count = resample_count(bvh.num_frames, bvh.fps, fps)
        what = (
            f"the frame count after resampling {bvh.num_frames} frames from {bvh.fps:g} to "
            f"{fps:g} fps"
        )
    shown = int(count) if count < 1e15 else count
    check_count(bvh.source, what, shown, "max_frames", limits)
    check_count(
        bvh.source,
        f"frames x hierarchy nodes of the output ({shown} x {len(bvh.joints)})",
        count * len(bvh.joints),
        "max_values",
        limits,
    )
    return int(count)


def joint_positions(bvh: Bvh, quats: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """World positions (T, J, 3) of every node (End Sites included), in file units.

    position_j = position_parent + R_parent translation_j, R_j = R_parent local_j.
    """
    n = quats.shape[0]
    size = bucket(n, 256)
    q = np.zeros((size,) + quats.shape[1:], np.float32)
    q[..., 0] = 1.0
    q[:n] = quats
    t = np.zeros((size,) + trans.shape[1:], np.float32)
    t[:n] = trans
    pos = _joint_positions(jnp.asarray(q), jnp.asarray(t), tuple(bvh.parents))
    return np.asarray(pos, np.float64)[:n]


def rest_positions(bvh: Bvh) -> np.ndarray:
    """(J, 3) positions of the hierarchy with zero rotations and the OFFSETs as translations."""
    pos = np.zeros((len(bvh.joints), 3))
    for j, joint in enumerate(bvh.joints):
        pos[j] = joint.offset + (pos[joint.parent] if joint.parent >= 0 else 0.0)
    return pos


def bvh_positions(
    bvh: Bvh,
    fps: float | None = None,
    positions: str = "replace",
    *,
    limits: BvhLimits | None = None,
) -> np.ndarray:
    """Joint positions (T, J, 3) in file units, resampled to `fps` (None keeps the file's rate).

    `limits` (default DEFAULT_LIMITS) bounds the frames produced (see `check_output_frames`).
    """
    limits = limits or DEFAULT_LIMITS
    check_bvh(bvh, limits)
    check_output_frames(bvh, fps, limits)
    quats, trans = local_rotations(bvh), local_translations(bvh, positions)
    if fps is not None:
        quats, trans = resample(
            quats, trans, bvh.fps, fps, max_frames=limits.max_frames, where=bvh.source
        )
    return joint_positions(bvh, quats, trans)


def position_mode(bvh: Bvh) -> tuple[str, list[str]]:
    """Guess how position channels relate to OFFSETs: 'replace' or 'add', with notes.

    Joints whose OFFSET is zero do not care. For the others, channel values that hover around
    the OFFSET mean 'replace' (absolute local position); values near zero mean 'add' (a delta).
    """
    trans = local_translations(bvh, "replace")
    votes, notes = [], []
    for j, joint in enumerate(bvh.joints):
        if not joint.position_axes:
            continue
        axes = [AXIS_LETTERS.index(a) for a in joint.position_axes]
        off = joint.offset[axes]
        if np.linalg.norm(off) < 1e-9:
            continue
        mean = trans[:, j, axes].mean(axis=0)
        mode = "add" if np.linalg.norm(mean) < np.linalg.norm(mean - off) else "replace"
        votes.append(mode)
        notes.append(
            f"{joint.name}: position channels {'added to' if mode == 'add' else 'replace'} "
            f"its OFFSET {np.round(joint.offset, 3).tolist()} (guessed from their mean)"
        )
    mode = "add" if votes and votes.count("add") > votes.count("replace") else "replace"
    return mode, notes
