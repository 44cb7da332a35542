"""The Akhter & Black (CVPR 2015) pose-conditioned joint-angle prior, as pure jnp: the original
17-joint check (`check_akhter17`), the HumanML3D-22 adapter (`check_humanml22`: 13 bone flags,
a score 0..13) and the fallback prior, sharing one table pytree `PosePrior`, which also carries
the adapter's check mode, knee calibration and collar range. Rules and mapping choices:
docs/synthesis.md#the-17-joint-check-as-released,
docs/synthesis.md#the-humanml3d-22-adapter-mapping-choices and
docs/synthesis.md#knee-calibration-and-check-modes.
"""

from __future__ import annotations

from functools import partial

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.errors import DataError
from bmocap_jax.skeleton import bones
from bmocap_jax.skeleton import rotations as rot

Array = jax.Array

AKHTER_BLACK = "akhter_black_2015"
FALLBACK = "fallback_cones_v1"

EDGES: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 2), (2, 3), (3, 4), (1, 5), (5, 6), (6, 7), (1, 8),
    (0, 9), (9, 10), (10, 11), (11, 12), (0, 13), (13, 14), (14, 15), (15, 16),
)
BONE_NAMES: tuple[str, ...] = (
    "back-bone", "R-shldr", "R-Uarm", "R-Larm", "L-shldr", "L-Uarm", "L-Larm", "head",
    "R-hip", "R-Uleg", "R-Lleg", "R-feet", "L-hip", "L-Uleg", "L-Lleg", "L-feet",
)
CHILD_BONES: tuple[int, ...] = (2, 3, 5, 6, 7, 9, 10, 11, 13, 14, 15)  # bone tested by cell k
PARENT_BONES: tuple[int, ...] = (1, 2, 4, 5, 1, 8, 9, 10, 12, 13, 14)  # its parent bone
FIRST_LEVEL_CELLS: tuple[int, ...] = (0, 2, 4, 5, 8)
SECOND_LEVEL_CELLS: tuple[int, ...] = (1, 3, 6, 7, 9, 10)
HIP_CELLS: tuple[int, ...] = (5, 8)
TORSO_BONES: tuple[int, ...] = (0, 1, 4, 8, 12)
NUM_CELLS = 11
NUM_PRIOR_JOINTS = 17
NUM_PRIOR_BONES = 16

# HumanML3D adapter.
HUMANML_TO_PRIOR: tuple[int, ...] = (0, 9, 17, 19, 21, 16, 18, 20, 15, 2, 5, 8, 11, 1, 4, 7, 10)
LIMB_TO_PRIOR_BONE: tuple[int, ...] = (7, -1, 2, 3, -1, 5, 6, 9, 10, 11, 13, 14, 15)
COLLAR_CELLS = {1: 0, 4: 2}  # B1 -> R upper-arm mask, B4 -> L upper-arm mask ("occupancy" rule)
COLLAR_RULES = ("valid", "occupancy", "range")
HEAD_BONES = ("neck", "spine3")
MAX_SCORE = bones.NUM_LIMB_BONES

# Check modes of the adapter (docs/synthesis.md#knee-calibration-and-check-modes).
CHECK_MODES = ("calibrated", "uncalibrated", "no-feet")
DEFAULT_CHECK_MODE = "calibrated"
SHIN_BONES = (8, 11)  # B8, B11: right, left shin
FOOT_BONES = (9, 12)  # B9, B12: their feet
COLLAR_BONES = (1, 4)  # B1, B4: right, left collar -> shoulder
# Prior joints (knee, ankle, foot) and thigh bone of each leg, right then left.
LEG_JOINTS17 = ((10, 11, 12), (14, 15, 16))
THIGH_BONES17 = (9, 13)
# Frontal shin offset of the HumanML3D (SMPL) skeleton, right / left, degrees:
# `estimate_knee_offset` on the shared clip 000000 (78 / 80 straight-knee frames, knee flexion
# under 10 degrees; clip 012314 has none). The SMPL knee joint sits 5-6 cm lateral of the
# hip-ankle line, so a straight leg reads as a 13-16 degree frontal bend.
HUMANML_KNEE_OFFSET_DEG = (12.8, -16.4)
STRAIGHT_KNEE_DEG = 10.0
# Collar range of the HumanML3D skeleton (collar_rule "range"): a cone per side (right, left)
# around the mean collar -> shoulder direction in F_col: `estimate_collar_range` on all 286
# frames of the two shared clips; half-angle = largest deviation (66.0 / 56.3 degrees, nearly
# all from 012314) + COLLAR_MARGIN_DEG.
HUMANML_COLLAR_AXIS = ((-0.980, -0.160, 0.122), (0.992, -0.120, -0.033))
HUMANML_COLLAR_HALF_ANGLE_DEG = (76.0, 66.3)
COLLAR_MARGIN_DEG = 10.0

GRID = (bones.NUM_THETA_BINS, bones.NUM_PHI_BINS)


@flax.struct.dataclass
class PosePrior:
    """The prior's tables as an immutable pytree (float32 / bool jnp arrays).

    occupancy: (11, 121, 61) bool; the masks of the first-level cells (other cells all False).
    plane: (11, 121, 61, 4) separating planes (n, d) with |n| = 1, indexed by the parent's bin.
    plane_ok: (11, 121, 61) bool; False where the stored plane is missing (NaN).
    plane_axes: (11, 121, 61, 2, 3) the in-plane axes (columns 2 and 3 of Gram-Schmidt of
      (n, E2, n x E2)) onto which the child is projected.
    bounds: (11, 121, 61, 4) (min1, max1, min2, max2) of that projection.
    helper: (3,) the prior's vector `a`; static_bones: (16, 3) bone vectors of the static pose.
    knee_offset: (2,) frontal shin offsets (right, left), radians, removed in "calibrated" mode.
    collar_axis: (2, 3) unit centre and collar_cos: (2,) cosine of the half-angle of the cone
      within which B1 / B4 are valid under collar_rule "range".
    name: which prior this is (AKHTER_BLACK or FALLBACK); static.
    check_mode: how the HumanML3D adapter judges the legs (CHECK_MODES); static. The 17-joint
      check ignores it.
    """

    occupancy: Array
    plane: Array
    plane_ok: Array
    plane_axes: Array
    bounds: Array
    helper: Array
    static_bones: Array
    knee_offset: Array
    collar_axis: Array
    collar_cos: Array
    name: str = flax.struct.field(pytree_node=False, default=AKHTER_BLACK)
    check_mode: str = flax.struct.field(pytree_node=False, default=DEFAULT_CHECK_MODE)

    @property
    def frame_spec(self) -> bones.FrameSpec:
        """Helper and rest vectors for the local bone frames of `skeleton.bones`."""
        rest = [jnp.zeros(3, jnp.float32)] * bones.NUM_LIMB_BONES
        for b, parent in enumerate(bones.PARENT_LIMB):
            if parent >= 0:
                rest[b] = self.static_bones[LIMB_TO_PRIOR_BONE[parent]]
        return bones.FrameSpec(helper=self.helper, rest=jnp.stack(rest))


def _gram_schmidt_np(cols: np.ndarray) -> np.ndarray:
    """Column Gram-Schmidt of (..., 3, 3) float64 arrays."""
    out = np.zeros_like(cols)
    for i in range(3):
        v = cols[..., :, i].copy()
        for j in range(i):
            v -= np.sum(out[..., :, j] * cols[..., :, i], axis=-1, keepdims=True) * out[..., :, j]
        out[..., :, i] = v / np.linalg.norm(v, axis=-1, keepdims=True)
    return out


def _unit_np(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def build_prior(
    occupancy: dict[int, np.ndarray],
    planes: dict[int, np.ndarray],
    e2: dict[int, np.ndarray],
    bounds: dict[int, np.ndarray],
    helper: np.ndarray,
    static_bones: np.ndarray,
    name: str,
    knee_offset_deg: tuple[float, float] = HUMANML_KNEE_OFFSET_DEG,
) -> PosePrior:
    """Assemble a PosePrior from per-cell NumPy tables (float64 math, float32 storage).

    occupancy[k] (121, 61) for k in FIRST_LEVEL_CELLS; planes[k] (121, 61, 4) raw (n, d) with any
    norm, e2[k] (121, 61, 3), bounds[k] (121, 61, 4) for k in SECOND_LEVEL_CELLS. The knee
    offsets (degrees) and the HumanML3D collar range complete it; the mode is the default.
    """
    occ = np.zeros((NUM_CELLS,) + GRID, bool)
    plane = np.full((NUM_CELLS,) + GRID + (4,), np.nan)
    axes = np.full((NUM_CELLS,) + GRID + (2, 3), np.nan)
    bnd = np.full((NUM_CELLS,) + GRID + (4,), np.nan)
    for k in FIRST_LEVEL_CELLS:
        occ[k] = np.asarray(occupancy[k]) != 0
    for k in SECOND_LEVEL_CELLS:
        q = np.asarray(planes[k], np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            q = q / np.linalg.norm(q[..., :3], axis=-1, keepdims=True)
            n = q[..., :3]
            e = np.asarray(e2[k], np.float64)
            t = _gram_schmidt_np(np.stack([n, e, np.cross(n, e)], axis=-1))
        plane[k] = q
        axes[k] = np.swapaxes(t[..., :, 1:], -1, -2)
        bnd[k] = np.asarray(bounds[k], np.float64)
    ok = np.isfinite(plane).all(-1) & np.isfinite(axes).all((-1, -2)) & np.isfinite(bnd).all(-1)
    return PosePrior(
        occupancy=jnp.asarray(occ),
        plane=jnp.asarray(np.where(ok[..., None], plane, 0.0), jnp.float32),
        plane_ok=jnp.asarray(ok),
        plane_axes=jnp.asarray(np.where(ok[..., None, None], axes, 0.0), jnp.float32),
        bounds=jnp.asarray(np.where(ok[..., None], bnd, 0.0), jnp.float32),
        helper=jnp.asarray(np.asarray(helper, np.float64).reshape(3), jnp.float32),
        static_bones=jnp.asarray(np.asarray(static_bones, np.float64).reshape(16, 3), jnp.float32),
        knee_offset=jnp.asarray(np.radians(knee_offset_deg), jnp.float32),
        collar_axis=jnp.asarray(_unit_np(np.asarray(HUMANML_COLLAR_AXIS)), jnp.float32),
        collar_cos=jnp.asarray(np.cos(np.radians(HUMANML_COLLAR_HALF_ANGLE_DEG)), jnp.float32),
        name=name,
    )


# ---------------------------------------------------------------------------------------------
# The fallback prior.

# First-level cones in the torso frame (axis 1 = subject's left -> right, axis 2 = down,
# axis 3 = backward), for the bone vector parent - child: (centre direction, half-angle degrees).
FALLBACK_CONES: dict[int, tuple[tuple[float, float, float], float]] = {
    0: ((-0.3, -0.6, 0.7), 110.0),  # R upper arm (shoulder - elbow): hanging/forward, 110 deg
    2: ((0.3, -0.6, 0.7), 110.0),  # L upper arm
    4: ((0.0, 1.0, 0.15), 50.0),  # head (neck - head points down): 50 deg around upright
    5: ((0.0, -0.7, 0.7), 80.0),  # R thigh (hip - knee): centred at 45 deg flexion, 80 deg
    8: ((0.0, -0.7, 0.7), 80.0),  # L thigh
}
# Second-level: the child bone must lie within this angle of its parent bone (the local axis 1):
# elbows and knees bend at most 150 degrees, the ankle-foot bone makes at most 130 degrees with
# the shin (parent - child signs: a straight limb is 0 degrees).
FALLBACK_MAX_BEND: dict[int, float] = {1: 150.0, 3: 150.0, 6: 150.0, 7: 130.0, 9: 150.0, 10: 130.0}


def _cell_centres() -> np.ndarray:
    """(121, 61, 3) unit directions of the bin centres."""
    theta = np.radians(-180.0 + bones.BIN_DEG * (np.arange(GRID[0]) + 0.5))
    phi = np.radians(-90.0 + bones.BIN_DEG * (np.arange(GRID[1]) + 0.5))
    t, p = np.meshgrid(theta, phi, indexing="ij")
    return np.stack([np.cos(p) * np.cos(t), np.cos(p) * np.sin(t), np.sin(p)], axis=-1)


def fallback_prior() -> PosePrior:
    """A built-in joint-range prior with the PosePrior layout, for use **only when asked for**.

    It is not the Akhter & Black model: first-level bones are valid inside a fixed cone per bone
    (`FALLBACK_CONES`, bin centre within the half-angle; bins beyond +180 / +90 degrees stay
    empty as in the real tables), second-level bones within a maximum bend from their parent
    bone (`FALLBACK_MAX_BEND`), independent of the parent's bin; the bounds are [-1, 1] (no
    limit). The helper is (0, 0, 1) and the static bones are (0, 1, 0), so that child frames
    are always defined. Its flags carry no anatomical data; results made with it must say so.
    """
    centres = _cell_centres()
    occupancy = {}
    for k, (centre, half_angle) in FALLBACK_CONES.items():
        c = np.asarray(centre) / np.linalg.norm(centre)
        occ = centres @ c >= np.cos(np.radians(half_angle))
        occ[-1, :] = False
        occ[:, -1] = False
        occupancy[k] = occ
    planes, e2, bnd = {}, {}, {}
    for k, max_bend in FALLBACK_MAX_BEND.items():
        planes[k] = np.broadcast_to(
            np.array([-1.0, 0.0, 0.0, np.cos(np.radians(max_bend))]), GRID + (4,)
        )
        e2[k] = np.broadcast_to(np.array([0.0, 1.0, 0.0]), GRID + (3,))
        bnd[k] = np.broadcast_to(np.array([-1.0, 1.0, -1.0, 1.0]), GRID + (4,))
    static = np.tile(np.array([0.0, 1.0, 0.0]), (16, 1))
    # Its child frames are not the prior's (axis 2 of a shin frame is not frontal), so the knee
    # calibration is zero: "calibrated" and "uncalibrated" agree for the fallback.
    return build_prior(
        occupancy, planes, e2, bnd, np.array([0.0, 0.0, 1.0]), static, FALLBACK, (0.0, 0.0)
    )


# ---------------------------------------------------------------------------------------------
# The original 17-joint check.


def _bone_vectors17(pose: Array) -> Array:
    parents = [p for p, _ in EDGES]
    children = [c for _, c in EDGES]
    return pose[..., parents, :] - pose[..., children, :]


def _occupied(prior: PosePrior, k, local: Array) -> tuple[Array, tuple[Array, Array, Array]]:
    tb, pb, finite = bones.angle_bins(local)
    return jnp.logical_and(finite, prior.occupancy[k, tb, pb]), (tb, pb, finite)


def _second_level_ok(prior: PosePrior, k: int, local: Array, parent_bins) -> Array:
    """Plane + bounds test of a unit local vector, at the parent's bin (NaN local: passes)."""
    tp, pp, finite = parent_bins
    q = prior.plane[k, tp, pp]
    axes = prior.plane_axes[k, tp, pp]
    lo1, hi1, lo2, hi2 = (prior.bounds[k, tp, pp][..., i] for i in range(4))
    side = jnp.sum(q[..., :3] * local, axis=-1) + q[..., 3]
    u1 = jnp.sum(axes[..., 0, :] * local, axis=-1)
    u2 = jnp.sum(axes[..., 1, :] * local, axis=-1)
    fails = (side > 0) | (u1 < lo1) | (u1 > hi1) | (u2 < lo2) | (u2 > hi2)
    return finite & prior.plane_ok[k, tp, pp] & ~fails


def _unit(v: Array) -> Array:
    return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True))


# The check, vectorised over cells: first-level cells, then the second-level cells whose frame
# is built on a torso frame (stage A: forearms and shins), then those built on a shin's frame
# (stage B: the feet, the chained foot frame).
_FIRST = FIRST_LEVEL_CELLS
_STAGE_A = (1, 3, 6, 9)
_STAGE_B = (7, 10)
_STAGE_B_PREV = (2, 3)  # position in _STAGE_A of the cell whose frame stage B builds on
_SECOND = _STAGE_A + _STAGE_B
_BIN_ORDER = _FIRST + _SECOND  # cells in the order their bones are binned


def _check17(prior: PosePrior, pose: Array) -> Array:
    """One pose (17, 3) -> (16,) bool (the rules of the module docstring, cells in parallel)."""
    bvec = _bone_vectors17(pose)
    shoulder = bones.torso_frame(bvec[4] - bvec[1], bvec[0])
    hip = bones.torso_frame(bvec[12] - bvec[8], bvec[0])
    torso_of_cell = lambda k: hip if k in HIP_CELLS else shoulder
    first_frames = jnp.stack([torso_of_cell(k) for k in _FIRST])
    prev_a = jnp.stack([torso_of_cell(k - 1) for k in _STAGE_A])
    par_a = np.array([PARENT_BONES[k] for k in _STAGE_A])
    frames_a = bones.child_frame(
        prev_a, _unit(bvec[par_a]), prior.static_bones[par_a], prior.helper
    )
    par_b = np.array([PARENT_BONES[k] for k in _STAGE_B])
    frames_b = bones.child_frame(
        frames_a[np.array(_STAGE_B_PREV)],
        _unit(bvec[par_b]),
        prior.static_bones[par_b],
        prior.helper,
    )
    frames = jnp.concatenate([first_frames, frames_a, frames_b])  # (11, 3, 3), _BIN_ORDER
    tested = np.array([CHILD_BONES[k] for k in _BIN_ORDER])
    local = _unit(bones.matTvec(frames, bvec[tested]))
    tb, pb, finite = bones.angle_bins(local)
    nf = len(_FIRST)
    first_ok = finite[:nf] & prior.occupancy[jnp.asarray(_FIRST), tb[:nf], pb[:nf]]
    position = {CHILD_BONES[k]: i for i, k in enumerate(_BIN_ORDER)}
    parent_pos = jnp.asarray([position[PARENT_BONES[k]] for k in _SECOND])
    second_ok = _second_level_ok(
        prior,
        jnp.asarray(_SECOND),
        local[nf:],
        (tb[parent_pos], pb[parent_pos], finite[parent_pos]),
    )
    flags = jnp.ones(NUM_PRIOR_BONES, bool)
    flags = flags.at[tested[:nf]].set(first_ok)
    return flags.at[tested[nf:]].set(second_ok)


MIN_BUCKET = 256


def bucket_size(n: int) -> int:
    """Batch size a check is compiled for: the next power of two >= n (at least MIN_BUCKET)."""
    return max(MIN_BUCKET, 1 << max(0, (int(n) - 1).bit_length()))


def _bucketed(jitted, x, core: int, **static) -> Array:
    """Flatten the leading axes of x, pad them to `bucket_size` (so that few batch sizes are
    ever compiled), apply the jitted batch function, and restore the shape."""
    x = jnp.asarray(x, jnp.float32)
    lead = x.shape[: x.ndim - core]
    flat = x.reshape((-1,) + x.shape[x.ndim - core :])
    n = flat.shape[0]
    if n == 0:
        return jitted(jnp.zeros((1,) + flat.shape[1:], jnp.float32), **static)[:0].reshape(
            lead + (-1,)
        )
    size = bucket_size(n)
    padded = (
        jnp.concatenate([flat, jnp.broadcast_to(flat[:1], (size - n,) + flat.shape[1:])])
        if size > n
        else flat
    )
    out = jitted(padded, **static)[:n]
    return out.reshape(lead + out.shape[1:])


@jax.jit
def _check17_batch(prior: PosePrior, poses: Array) -> Array:
    return jax.vmap(partial(_check17, prior))(poses)


def check_akhter17(prior: PosePrior, poses: Array) -> Array:
    """(..., 17, 3) poses in the prior's joint order (rows = joints) -> (..., 16) bool flags.

    Jitted and vmapped; batches are padded to power-of-two buckets (`bucket_size`). Inside
    other traced code use the per-pose `check_pose17`.
    """
    return _bucketed(partial(_check17_batch, prior), poses, 2)


# ---------------------------------------------------------------------------------------------
# The HumanML3D-22 adapter.


def humanml_to_prior17(joints: Array, head_bone: str = "neck") -> Array:
    """(..., 22, 3) HumanML3D joints -> (..., 17, 3) prior pose (reflected coordinates)."""
    if head_bone not in HEAD_BONES:
        raise ValueError(f"head_bone must be one of {HEAD_BONES}, got {head_bone!r}")
    q = bones.reflect(jnp.asarray(joints))
    pose = q[..., list(HUMANML_TO_PRIOR), :]
    if head_bone == "neck":
        head = q[..., 9, :] + q[..., 15, :] - q[..., 12, :]
        pose = pose.at[..., 8, :].set(head)
    return pose


def _check_mode(prior: PosePrior) -> str:
    if prior.check_mode not in CHECK_MODES:
        raise ValueError(f"check_mode must be one of {CHECK_MODES}, got {prior.check_mode!r}")
    return prior.check_mode


def with_check_mode(prior: PosePrior, mode: str) -> PosePrior:
    """The same prior with another adapter check mode (CHECK_MODES)."""
    out = prior.replace(check_mode=mode)
    _check_mode(out)
    return out


def _rotate_frontal(v: Array, angle: Array) -> Array:
    """Rotate child-frame vectors (..., 3) about their frame's axis 2 (the knee's front-back
    axis for a shin); a positive angle lowers phi."""
    return bones.rotate_about_local_axis(v, jnp.ones(v.shape[:-1], jnp.int32), angle)


def calibrate_local(prior: PosePrior, directions: Array) -> Array:
    """(..., 13, 3) local directions -> the same with each lower leg (shin and foot, rigidly)
    rotated at the knee by knee_offset about the shin frame's axis 2, which lowers the shin's
    frontal angle atan2(z, x) by that much; feet re-expressed in their new frames. The local
    form of `calibrate_pose17`."""
    spec = prior.frame_spec
    directions = jnp.asarray(directions)
    shin = directions[..., SHIN_BONES, :]
    foot = directions[..., FOOT_BONES, :]
    rest = spec.rest[np.array(FOOT_BONES)]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=directions.dtype), shin.shape + (3,))
    # Work in the shin frame's coordinates: the foot's previous frame is then the identity.
    foot_vec = bones.matvec(bones.child_frame(eye, shin, rest, spec.helper), foot)
    new_shin = _rotate_frontal(shin, prior.knee_offset)
    new_foot = _rotate_frontal(foot_vec, prior.knee_offset)
    new_frame = bones.child_frame(eye, new_shin, rest, spec.helper)
    out = directions.at[..., SHIN_BONES, :].set(new_shin)
    return out.at[..., FOOT_BONES, :].set(bones.matTvec(new_frame, new_foot))


def calibrate_pose17(prior: PosePrior, pose: Array) -> Array:
    """(17, 3) prior pose -> the same with each ankle and foot rotated about the knee by
    knee_offset (right hand) about the shin frame's axis 2 (the joint form of `calibrate_local`)."""
    bvec = _bone_vectors17(pose)
    hip = bones.torso_frame(bvec[12] - bvec[8], bvec[0])
    for side, thigh in enumerate(THIGH_BONES17):
        frame = bones.child_frame(
            hip, _unit(bvec[thigh]), prior.static_bones[thigh], prior.helper
        )
        q = rot.quat_about_axis(frame[:, 1], prior.knee_offset[side])
        knee, ankle, foot = LEG_JOINTS17[side]
        lower = pose[np.array([ankle, foot])] - pose[knee]
        pose = pose.at[np.array([ankle, foot])].set(pose[knee] + rot.qrot(q, lower))
    return pose


def _collar_in_range(prior: PosePrior, local: Array) -> Array:
    """(..., 2, 3) unit B1 / B4 directions in F_col -> (..., 2) inside the collar cones."""
    cos = jnp.sum(local * prior.collar_axis, axis=-1)
    return jnp.isfinite(cos) & (cos >= prior.collar_cos)


def _collar_flags(prior: PosePrior, joints: Array, collar_rule: str) -> dict[int, Array]:
    if collar_rule == "valid":
        return {}
    q = bones.reflect(joints)
    frame = bones.torso_frames(q)["col"]
    local = jnp.stack([
        _unit(bones.matTvec(frame, q[bones.LIMB_BONES[b][0]] - q[bones.LIMB_BONES[b][1]]))
        for b in COLLAR_BONES
    ])
    if collar_rule == "range":
        ok = _collar_in_range(prior, local)
    else:
        ok = [_occupied(prior, COLLAR_CELLS[b], local[i])[0] for i, b in enumerate(COLLAR_BONES)]
    return {b: ok[i] for i, b in enumerate(COLLAR_BONES)}


def _check22(prior: PosePrior, joints: Array, collar_rule: str, head_bone: str) -> Array:
    mode = _check_mode(prior)
    pose = humanml_to_prior17(joints, head_bone)
    if mode == "calibrated":
        pose = calibrate_pose17(prior, pose)
    flags16 = _check17(prior, pose)
    if mode == "no-feet":
        flags16 = flags16.at[np.array([11, 15])].set(True)
    collars = _collar_flags(prior, joints, collar_rule)
    out = []
    for b, pb in enumerate(LIMB_TO_PRIOR_BONE):
        out.append(flags16[pb] if pb >= 0 else collars.get(b, jnp.array(True)))
    return jnp.stack(out)


@partial(jax.jit, static_argnames=("collar_rule", "head_bone"))
def _check22_batch(prior: PosePrior, joints: Array, collar_rule: str, head_bone: str) -> Array:
    return jax.vmap(partial(_check22, prior, collar_rule=collar_rule, head_bone=head_bone))(joints)


def check_humanml22(
    prior: PosePrior, joints: Array, collar_rule: str = "valid", head_bone: str = "neck"
) -> Array:
    """(..., 22, 3) HumanML3D joints -> (..., 13) bool flags for B0..B12 (jitted, vmapped,
    bucketed like `check_akhter17`; per pose inside traced code: `score_single`), in the
    prior's `check_mode` (`with_check_mode`)."""
    if collar_rule not in COLLAR_RULES:
        raise ValueError(f"collar_rule must be one of {COLLAR_RULES}, got {collar_rule!r}")
    if head_bone not in HEAD_BONES:
        raise ValueError(f"head_bone must be one of {HEAD_BONES}, got {head_bone!r}")
    return _bucketed(
        partial(_check22_batch, prior), joints, 2, collar_rule=collar_rule, head_bone=head_bone
    )


def validity_score(
    prior: PosePrior, joints: Array, collar_rule: str = "valid", head_bone: str = "neck"
) -> Array:
    """(..., 22, 3) -> (...,) int32: number of valid bones among B0..B12 (0..13)."""
    flags = check_humanml22(prior, joints, collar_rule=collar_rule, head_bone=head_bone)
    return jnp.sum(flags.astype(jnp.int32), axis=-1)


# Local-direction form of the adapter: B index -> model cell, and for second-level cells the B
# index of the parent bone (whose bin selects the plane).
LIMB_CELL: tuple[int, ...] = (4, -1, 0, 1, -1, 2, 3, 5, 6, 7, 8, 9, 10)
LIMB_PARENT: tuple[int, ...] = (-1, -1, -1, 2, -1, -1, 5, -1, 7, 8, -1, 10, 11)


def check_local(prior: PosePrior, directions: Array, collar_rule: str = "valid") -> Array:
    """(13, 3) local limb directions of `skeleton.bones.to_local` -> (13,) bool flags.

    The frames of `skeleton.bones` are the prior's frames (for head_bone="neck"), so a pose's
    local directions are exactly the unit local vectors the check bins: this gives the flags of
    `check_humanml22` without rebuilding the pose (as EvoSkeleton checks children before
    rebuilding them). Equal to the joint form up to float rounding at bin and plane edges,
    in every check mode (the calibration has both forms, `calibrate_local` / `calibrate_pose17`).
    """
    if collar_rule not in COLLAR_RULES:
        raise ValueError(f"collar_rule must be one of {COLLAR_RULES}, got {collar_rule!r}")
    mode = _check_mode(prior)
    if mode == "calibrated":
        directions = calibrate_local(prior, directions)
    tb, pb, finite = bones.angle_bins(directions)
    first = np.array([b for b, c in enumerate(LIMB_CELL) if c in FIRST_LEVEL_CELLS])
    second = np.array([b for b, c in enumerate(LIMB_CELL) if c in SECOND_LEVEL_CELLS])
    cells_first = np.array([LIMB_CELL[b] for b in first])
    cells_second = np.array([LIMB_CELL[b] for b in second])
    parents = np.array([LIMB_PARENT[b] for b in second])
    flags = jnp.ones(bones.NUM_LIMB_BONES, bool)
    flags = flags.at[first].set(finite[first] & prior.occupancy[cells_first, tb[first], pb[first]])
    ok = _second_level_ok(
        prior, cells_second, directions[second], (tb[parents], pb[parents], finite[parents])
    )
    flags = flags.at[second].set(ok)
    if mode == "no-feet":
        flags = flags.at[np.array(FOOT_BONES)].set(True)
    collars = np.array(COLLAR_BONES)
    if collar_rule == "occupancy":
        cells = np.array([COLLAR_CELLS[b] for b in COLLAR_BONES])
        flags = flags.at[collars].set(
            finite[collars] & prior.occupancy[cells, tb[collars], pb[collars]]
        )
    elif collar_rule == "range":
        flags = flags.at[collars].set(_collar_in_range(prior, directions[collars]))
    return flags


def score_local(prior: PosePrior, directions: Array, collar_rule: str = "valid") -> Array:
    """(13, 3) local directions -> () int32 score (see `check_local`)."""
    return jnp.sum(check_local(prior, directions, collar_rule).astype(jnp.int32))


def score_single(
    prior: PosePrior, joints: Array, collar_rule: str = "valid", head_bone: str = "neck"
) -> Array:
    """Unjitted per-pose score (22, 3) -> () int32, for use inside other traced functions."""
    return jnp.sum(_check22(prior, joints, collar_rule, head_bone).astype(jnp.int32))


def score_histogram(scores: np.ndarray) -> np.ndarray:
    """(N,) scores -> (14,) counts of 0..13."""
    return np.bincount(np.asarray(scores, np.int64).ravel(), minlength=MAX_SCORE + 1)[
        : MAX_SCORE + 1
    ]


# ---------------------------------------------------------------------------------------------
# Calibration from data.


def _checked_joints(joints) -> np.ndarray:
    arr = np.asarray(joints)
    if arr.ndim != 3 or arr.shape[1:] != (22, 3) or arr.shape[0] == 0:
        raise DataError(f"joints: shape {arr.shape}, expected (N, 22, 3) with N >= 1")
    if not np.issubdtype(arr.dtype, np.floating) or not np.isfinite(arr).all():
        raise DataError("joints: expected finite floating-point coordinates")
    return arr.astype(np.float32)


@jax.jit
def _local_batch(spec: bones.FrameSpec, joints: Array) -> Array:
    return bones.to_local(joints, spec)[0]


def _local_directions(prior: PosePrior, joints: np.ndarray) -> np.ndarray:
    """(N, 22, 3) -> (N, 13, 3) float64 local directions (bucketed: few compiled sizes)."""
    return np.asarray(_bucketed(partial(_local_batch, prior.frame_spec), joints, 2), np.float64)


def estimate_knee_offset(
    prior: PosePrior, joints, max_flexion_deg: float = STRAIGHT_KNEE_DEG
) -> np.ndarray:
    """(N, 22, 3) joints -> (2,) frontal shin offsets (right, left), radians: the median frontal
    angle atan2(z, x) of the shin in its child frame over the straight-knee frames (flexion
    |atan2(y, x)| below `max_flexion_deg`). Use with `with_calibration`."""
    if not 0.0 < max_flexion_deg <= 90.0:
        raise ValueError(f"max_flexion_deg must be in (0, 90], got {max_flexion_deg}")
    shin = _local_directions(prior, _checked_joints(joints))[:, list(SHIN_BONES)]
    flexion = np.degrees(np.arctan2(shin[..., 1], shin[..., 0]))
    frontal = np.arctan2(shin[..., 2], shin[..., 0])
    out = []
    for side, name in enumerate(("right", "left")):
        straight = np.abs(flexion[:, side]) < max_flexion_deg
        if not straight.any():
            raise DataError(
                f"joints: no straight-knee frame for the {name} leg (knee flexion under "
                f"{max_flexion_deg:g} degrees); pass frames with straight legs"
            )
        out.append(np.median(frontal[straight, side]))
    return np.asarray(out)


def estimate_collar_range(
    prior: PosePrior, joints, margin_deg: float = COLLAR_MARGIN_DEG
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 22, 3) joints -> ((2, 3) unit cone axes, (2,) half-angles in radians) of B1 / B4 in
    F_col: the mean direction, and the largest deviation from it plus `margin_deg`."""
    if not 0.0 <= margin_deg <= 180.0:
        raise ValueError(f"margin_deg must be in [0, 180], got {margin_deg}")
    collars = _local_directions(prior, _checked_joints(joints))[:, list(COLLAR_BONES)]
    axis = _unit_np(collars.mean(0))
    spread = np.arccos(np.clip(np.sum(collars * axis, -1), -1.0, 1.0)).max(0)
    return axis, np.minimum(spread + np.radians(margin_deg), np.pi)


def with_calibration(
    prior: PosePrior, knee_offset=None, collar_axis=None, collar_half_angle=None
) -> PosePrior:
    """The same prior with other knee offsets ((2,) radians) and / or collar cones ((2, 3) axes,
    (2,) half-angles in radians), e.g. from `estimate_knee_offset` / `estimate_collar_range`."""
    fields = {}
    for name, value, shape in (("knee_offset", knee_offset, (2,)),
                               ("collar_axis", collar_axis, (2, 3)),
                               ("collar_half_angle", collar_half_angle, (2,))):
        if value is None:
            continue
        arr = np.asarray(value, np.float64)
        if arr.shape != shape or not np.isfinite(arr).all():
            raise ValueError(f"{name}: expected finite values of shape {shape}, got {arr.shape}")
        fields[name] = arr
    if "collar_axis" in fields:
        fields["collar_axis"] = _unit_np(fields["collar_axis"])
    if "collar_half_angle" in fields:
        fields["collar_cos"] = np.cos(fields.pop("collar_half_angle"))
    return prior.replace(**{k: jnp.asarray(v, jnp.float32) for k, v in fields.items()})
