"""Hierarchical local bone representation of a HumanML3D pose: a torso plus 13 limb bones, each a
unit direction in the Akhter & Black prior's local frames (prior coordinates) and a length;
spherical angles, 3-degree bins and the per-bone coverage directions.
See docs/representation.md#bone-frames.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from bmocap_jax.skeleton import kinematics as kin
from bmocap_jax.skeleton import rotations as rot
from bmocap_jax.skeleton import topology as topo

Array = jax.Array

REFLECT: tuple[int, int, int] = (0, 2, 1)
BIN_DEG = 3.0
NUM_THETA_BINS = 121
NUM_PHI_BINS = 61
NUM_LIMB_BONES = 13

LIMB_BONES: tuple[tuple[int, int], ...] = (
    (12, 15), (14, 17), (17, 19), (19, 21), (13, 16), (16, 18), (18, 20),
    (2, 5), (5, 8), (8, 11), (1, 4), (4, 7), (7, 10),
)
LIMB_NAMES: tuple[str, ...] = (
    "head", "r_collar_shoulder", "r_shoulder_elbow", "r_elbow_wrist",
    "l_collar_shoulder", "l_shoulder_elbow", "l_elbow_wrist",
    "r_hip_knee", "r_knee_ankle", "r_ankle_foot", "l_hip_knee", "l_knee_ankle", "l_ankle_foot",
)
# Frame of each limb bone: a torso frame name, or None when it is a child frame of PARENT_LIMB.
LIMB_FRAME: tuple[str | None, ...] = (
    "up", "col", "up", None, "col", "up", None, "low", None, None, "low", None, None,
)
PARENT_LIMB: tuple[int, ...] = (-1, -1, -1, 2, -1, -1, 5, -1, 7, 8, -1, 10, 11)
BUILD_ORDER: tuple[int, ...] = (1, 4, 0, 2, 3, 5, 6, 7, 8, 9, 10, 11, 12)
TORSO_JOINTS: tuple[int, ...] = (0, 1, 2, 3, 6, 9, 12, 13, 14)
# Coverage: for each of the 21 bones (topology.BONES order) the limb index, or -1 for torso bones.
COVERAGE_LIMB: tuple[int, ...] = tuple(
    next((b for b, (_, c) in enumerate(LIMB_BONES) if c == child), -1) for _, child in topo.BONES
)

assert all(
    PARENT_LIMB[b] < 0 or LIMB_BONES[PARENT_LIMB[b]][1] == LIMB_BONES[b][0] for b in range(13)
)
assert sorted(BUILD_ORDER) == list(range(13))
assert sorted(TORSO_JOINTS + tuple(c for _, c in LIMB_BONES)) == list(range(topo.NUM_JOINTS))


@flax.struct.dataclass
class FrameSpec:
    """The two constant vectors child frames need (from the prior; see the module docstring).

    helper: (3,) the prior's `a`, in the parent frame's local coordinates.
    rest: (13, 3) for a child-framed bone, the static-pose vector of its parent bone (the prior's
      `di` column, used only when the parent bone is parallel to the helper); zero elsewhere.
    """

    helper: Array
    rest: Array


def reflect(points: Array) -> Array:
    """HumanML3D (x, y, z) <-> prior (x, z, y) on the last axis (its own inverse)."""
    return points[..., list(REFLECT)]


def matvec(m: Array, v: Array) -> Array:
    """m @ v for (..., 3, 3) and (..., 3), written out (bit-stable for any batch shape)."""
    return jnp.sum(m * v[..., None, :], axis=-1)


def matTvec(m: Array, v: Array) -> Array:
    """m.T @ v for (..., 3, 3) and (..., 3)."""
    return jnp.sum(m * v[..., :, None], axis=-2)


def _unit(v: Array) -> Array:
    return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True))


def torso_frame(side: Array, back: Array) -> Array:
    """Columns (e1, e2, e3) = Gram-Schmidt of (unit side, unit back, unit(side x back))."""
    e1 = _unit(side)
    b = _unit(back)
    e2 = _unit(b - jnp.sum(e1 * b, axis=-1, keepdims=True) * e1)
    e3 = rot.cross(e1, e2)
    return jnp.stack([e1, e2, e3], axis=-1)


def child_frame(prev: Array, parent_unit: Array, rest: Array, helper: Array) -> Array:
    """The prior's child frame: axis 1 = parent bone, axis 2 = its normal with the helper."""
    a = matvec(prev, jnp.broadcast_to(helper, parent_unit.shape))
    x1 = matvec(prev, jnp.broadcast_to(rest, parent_unit.shape))
    near = jnp.logical_or(
        jnp.linalg.norm(parent_unit - a, axis=-1) < 1e-4,
        jnp.linalg.norm(parent_unit + a, axis=-1) < 1e-4,
    )
    n = jnp.where(near[..., None], rot.cross(parent_unit, x1), rot.cross(a, parent_unit))
    n = _unit(n)
    return jnp.stack([parent_unit, n, rot.cross(parent_unit, n)], axis=-1)


def torso_frames(q: Array) -> dict[str, Array]:
    """F_up, F_low, F_col of a pose q (..., 22, 3) already in prior coordinates."""
    back = q[..., 0, :] - q[..., 9, :]
    return {
        "up": torso_frame(q[..., 17, :] - q[..., 16, :], back),
        "low": torso_frame(q[..., 2, :] - q[..., 1, :], back),
        "col": torso_frame(q[..., 14, :] - q[..., 13, :], back),
    }


def _frame(b: int, frames: dict, limb_frames: list, glob: list, spec: FrameSpec) -> Array:
    name = LIMB_FRAME[b]
    if name is not None:
        return frames[name]
    p = PARENT_LIMB[b]
    return child_frame(limb_frames[p], glob[p], spec.rest[b], spec.helper)


def to_local(joints: Array, spec: FrameSpec) -> tuple[Array, Array]:
    """(..., 22, 3) HumanML3D joints -> (directions (..., 13, 3) unit local, lengths (..., 13))."""
    q = reflect(joints)
    frames = torso_frames(q)
    limb_frames: list = [None] * NUM_LIMB_BONES
    glob: list = [None] * NUM_LIMB_BONES
    local: list = [None] * NUM_LIMB_BONES
    lengths: list = [None] * NUM_LIMB_BONES
    for b in range(NUM_LIMB_BONES):  # parents come first in index order
        parent, child = LIMB_BONES[b]
        vec = q[..., parent, :] - q[..., child, :]
        lengths[b] = jnp.sqrt(jnp.sum(vec * vec, axis=-1))
        glob[b] = vec / lengths[b][..., None]
        limb_frames[b] = _frame(b, frames, limb_frames, glob, spec)
        local[b] = _unit(matTvec(limb_frames[b], glob[b]))
    return jnp.stack(local, axis=-2), jnp.stack(lengths, axis=-1)


def torso_of(joints: Array) -> Array:
    """(..., 22, 3) -> (..., 9, 3): the joints evolution never moves, `TORSO_JOINTS` order."""
    return joints[..., list(TORSO_JOINTS), :]


def to_global(directions: Array, lengths: Array, torso: Array, spec: FrameSpec) -> Array:
    """Inverse of `to_local`: local unit directions (..., 13, 3), lengths (..., 13) and the
    torso (..., 9, 3) (HumanML3D coordinates) -> joints (..., 22, 3)."""
    shape = torso.shape[:-2]
    torso_q = reflect(torso)
    pos: list = [None] * topo.NUM_JOINTS
    for i, j in enumerate(TORSO_JOINTS):
        pos[j] = torso_q[..., i, :]
    back = pos[0] - pos[9]
    frames = {
        "low": torso_frame(pos[2] - pos[1], back),
        "col": torso_frame(pos[14] - pos[13], back),
    }
    limb_frames: list = [None] * NUM_LIMB_BONES
    glob: list = [None] * NUM_LIMB_BONES
    for b in BUILD_ORDER:
        if b == 0:  # F_up needs both rebuilt shoulders (B1 and B4 come first)
            frames["up"] = torso_frame(pos[17] - pos[16], back)
        parent, child = LIMB_BONES[b]
        limb_frames[b] = _frame(b, frames, limb_frames, glob, spec)
        glob[b] = matvec(limb_frames[b], directions[..., b, :])
        pos[child] = pos[parent] - lengths[..., b, None] * glob[b]
    out = jnp.stack([jnp.broadcast_to(p, shape + (3,)) for p in pos], axis=-2)
    return reflect(out)


def spherical_angles(v: Array) -> tuple[Array, Array]:
    """(..., 3) -> (theta, phi) in radians: atan2(y, x) and atan2(z, sqrt(x^2 + y^2))."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return jnp.arctan2(y, x), jnp.arctan2(z, jnp.sqrt(x * x + y * y))


def angle_bins(v: Array, bin_deg: float = BIN_DEG) -> tuple[Array, Array, Array]:
    """(..., 3) -> 0-based (theta bin, phi bin) int32, clipped to the grid, and a finite flag.

    Floor binning as the released prior code: floor((theta_deg + 180) / 3),
    floor((phi_deg + 90) / 3).
    Non-finite directions get bin 0 and finite = False.
    """
    theta, phi = spherical_angles(v)
    tb = jnp.floor((jnp.degrees(theta) + 180.0) / bin_deg)
    pb = jnp.floor((jnp.degrees(phi) + 90.0) / bin_deg)
    finite = jnp.logical_and(jnp.isfinite(tb), jnp.isfinite(pb))
    n_theta = round(360.0 / bin_deg) + 1
    n_phi = round(180.0 / bin_deg) + 1
    tb = jnp.clip(jnp.where(finite, tb, 0.0), 0, n_theta - 1).astype(jnp.int32)
    pb = jnp.clip(jnp.where(finite, pb, 0.0), 0, n_phi - 1).astype(jnp.int32)
    return tb, pb, finite


def heading_quat(joints: Array) -> Array:
    """(..., 22, 3) -> (..., 4): world -> heading frame (yaw about Y, forward onto +Z), from the
    hips-plus-shoulders across vector."""
    forward = kin.forward_from_across(kin.across_vector(joints))
    return kin.heading_from_forward(forward)


def coverage_directions(joints: Array, spec: FrameSpec) -> Array:
    """(..., 22, 3) -> (..., 21, 3) unit bone directions (child minus parent) in each bone's
    coverage frame, in `topology.BONES` order (see the module docstring)."""
    local, _ = to_local(joints, spec)
    heading = heading_quat(joints)
    out = []
    for (parent, child), limb in zip(topo.BONES, COVERAGE_LIMB):
        if limb >= 0:
            out.append(-local[..., limb, :])
        else:
            vec = rot.qrot(heading, joints[..., child, :] - joints[..., parent, :])
            out.append(_unit(vec))
    return jnp.stack(out, axis=-2)


def direction_bins(directions: Array, bin_deg: float = BIN_DEG) -> Array:
    """(..., 3) unit directions -> flat bin index theta_bin * 61 + phi_bin (int32); -1 if not
    finite."""
    tb, pb, finite = angle_bins(directions, bin_deg)
    n_phi = round(180.0 / bin_deg) + 1
    return jnp.where(finite, tb * n_phi + pb, -1)


def bone_histograms(joints: Array, spec: FrameSpec, mask: Array | None = None) -> Array:
    """(N, 22, 3) poses (optionally masked (N,)) -> (21, 121, 61) int32 direction counts."""
    flat = direction_bins(coverage_directions(joints, spec))  # (N, 21)
    keep = flat >= 0
    if mask is not None:
        keep = jnp.logical_and(keep, mask[:, None])
    cells = NUM_THETA_BINS * NUM_PHI_BINS
    bone = jnp.broadcast_to(jnp.arange(flat.shape[-1], dtype=jnp.int32)[None, :], flat.shape)
    index = jnp.where(keep, bone * cells + flat, flat.shape[-1] * cells)
    counts = jnp.zeros(flat.shape[-1] * cells + 1, jnp.int32).at[index.reshape(-1)].add(1)
    return counts[:-1].reshape(flat.shape[-1], NUM_THETA_BINS, NUM_PHI_BINS)


def rotate_about_local_axis(directions: Array, axis: Array, angle: Array) -> Array:
    """Rotate local unit vectors (..., 3) about their frame's x/y/z axis (int 0..2, (...)) by
    `angle` radians (...)."""
    basis = jnp.eye(3, dtype=directions.dtype)[axis]
    return rot.qrot(rot.quat_about_axis(basis, angle), directions)
