"""HumanML3D 263-dim motion features: joints <-> features, as pure jnp, in a "reference" mode
(the released data, quirks included) and a "corrected" one.
Layout and modes: docs/representation.md#the-263-dim-features.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.skeleton import kinematics as kin
from bmocap_jax.skeleton import rotations as rot
from bmocap_jax.skeleton import topology as topo

Array = jax.Array
MODES = ("reference", "corrected")
HEADING_SIGMA = 20.0  # frames, Gaussian smoothing of the per-frame forward direction


@dataclasses.dataclass(frozen=True)
class FeatureLayout:
    """Named slices of the HumanML3D feature vector for a skeleton of `num_joints` joints."""

    num_joints: int = topo.NUM_JOINTS

    @property
    def dim(self) -> int:
        return 4 + 9 * (self.num_joints - 1) + 3 * self.num_joints + 4

    @property
    def root_rot_velocity(self) -> slice:
        return slice(0, 1)

    @property
    def root_linear_velocity(self) -> slice:
        return slice(1, 3)

    @property
    def root_height(self) -> slice:
        return slice(3, 4)

    @property
    def root(self) -> slice:
        return slice(0, 4)

    @property
    def ric(self) -> slice:
        return slice(4, 4 + 3 * (self.num_joints - 1))

    @property
    def rot6d(self) -> slice:
        start = self.ric.stop
        return slice(start, start + 6 * (self.num_joints - 1))

    @property
    def local_velocity(self) -> slice:
        start = self.rot6d.stop
        return slice(start, start + 3 * self.num_joints)

    @property
    def foot_contact(self) -> slice:
        start = self.local_velocity.stop
        return slice(start, start + 4)

    @property
    def body(self) -> slice:
        """Everything but the 4 root features (the 259 inputs of trajectory recovery)."""
        return slice(4, self.dim)

    def groups(self) -> dict[str, slice]:
        """The seven feature groups, in order."""
        return {
            "root_rot_velocity": self.root_rot_velocity,
            "root_linear_velocity": self.root_linear_velocity,
            "root_height": self.root_height,
            "ric": self.ric,
            "rot6d": self.rot6d,
            "local_velocity": self.local_velocity,
            "foot_contact": self.foot_contact,
        }


LAYOUT = FeatureLayout()
FEATURE_DIM = LAYOUT.dim  # 263


def _check_mode(mode: str) -> None:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def gaussian_kernel(sigma: float, truncate: float = 4.0) -> np.ndarray:
    """SciPy's gaussian_filter1d weights: radius int(truncate * sigma + 0.5), normalised."""
    radius = int(truncate * sigma + 0.5)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    w = np.exp(-0.5 / sigma**2 * x**2)
    return (w / w.sum()).astype(np.float32)


SMOOTH_BLOCK = 64  # output frames per band-matrix product in smooth_nearest


def smooth_nearest(x: Array, sigma: float, length: Array | int | None = None) -> Array:
    """Gaussian smoothing along axis 0 with 'nearest' boundaries, like scipy's gaussian_filter1d.

    With `length`, frames at or after `length` are ignored: the clip's own last valid frame is
    the right boundary, so a padded clip smooths exactly like the clip alone.

    Computed in blocks of SMOOTH_BLOCK output frames, each one product of a constant band matrix
    (SMOOTH_BLOCK, SMOOTH_BLOCK + 2r) with its input window: a matmul instead of a (T, 2r + 1)
    gather per frame (10x faster at sigma 20, r = 80; the same sums in another order).
    """
    weights = gaussian_kernel(sigma)
    radius = (weights.shape[0] - 1) // 2
    n = x.shape[0]
    block = min(SMOOTH_BLOCK, n)
    blocks = -(-n // block)
    last = n - 1 if length is None else jnp.asarray(length) - 1
    frames = np.arange(blocks)[:, None] * block + np.arange(-radius, block + radius)[None, :]
    windows = x[jnp.clip(frames, 0, last)]  # (blocks, block + 2r, ...)
    band = np.zeros((block, block + 2 * radius), np.float32)
    for i in range(block):
        band[i, i : i + 2 * radius + 1] = weights
    out = jnp.einsum("ij,bj...->bi...", jnp.asarray(band, x.dtype), windows)
    return out.reshape((blocks * block,) + x.shape[1:])[:n]


def _hold_last_valid(joints: Array, length: Array) -> Array:
    """Replace frames at or after `length` by the last valid frame."""
    t = jnp.arange(joints.shape[0])
    idx = jnp.minimum(t, length - 1)
    return joints[idx]


def per_frame_heading(global_joints: Array, mode: str, length: Array | int | None = None) -> Array:
    """r_rot (T, 4): world -> heading frame, from the smoothed per-frame forward direction."""
    across = kin.across_vector(global_joints, quirk=(mode == "reference"))
    forward = smooth_nearest(kin.forward_from_across(across), HEADING_SIGMA, length)
    heading = kin.heading_from_forward(forward)
    heading = heading.at[0].set(rot.identity_quat((), heading.dtype))
    if mode == "corrected":
        heading = rot.qfix(heading, axis=0)
    return heading


def canonicalize(
    joints: Array, mode: str = "reference", length: Array | int | None = None
) -> Array:
    """Uniform skeleton, floor at y=0, frame-0 root XZ at the origin, facing +Z at frame 0.

    Returns the "global positions" of the reference code, (T, J, 3).
    """
    _check_mode(mode)
    n = joints.shape[0]
    length = n if length is None else length
    joints = _hold_last_valid(joints, jnp.asarray(length))
    joints = kin.uniform_skeleton(joints)
    joints = joints.at[..., 1].add(-jnp.min(joints[..., 1]))
    origin = joints[0, 0] * jnp.array([1.0, 0.0, 1.0], joints.dtype)
    joints = joints - origin
    if mode == "reference":
        forward = rot.normalize(kin.forward_from_across(kin.across_vector(joints[0])))
    else:
        across = kin.across_vector(joints)
        forward = smooth_nearest(kin.forward_from_across(across), HEADING_SIGMA, length)[0]
    facing = kin.heading_from_forward(forward)
    return rot.qrot(facing, joints)


def foot_contacts(global_joints: Array, threshold: float = topo.FOOT_CONTACT_THRESHOLD) -> Array:
    """(T, J, 3) -> (T-1, 4) float: squared step of ankle/foot joints below threshold."""
    feet = global_joints[:, list(topo.FOOT_JOINTS)]
    step = jnp.sum((feet[1:] - feet[:-1]) ** 2, axis=-1)
    return (step < threshold).astype(global_joints.dtype)


def _encode_canonical(g: Array, mode: str, length) -> Array:
    """Features (T-1, 263) from canonical global positions g (T, J, 3)."""
    r_rot = per_frame_heading(g, mode, length)
    local = kin.inverse_kinematics(g, r_rot, topo.rotation_parents(mode == "corrected"))
    cont6d = rot.quat_to_cont6d(local[:, 1:]).reshape(g.shape[0], -1)
    r_velocity = rot.qmul(r_rot[1:], rot.qinv(r_rot[:-1]))
    yaw_rate = jnp.arcsin(jnp.clip(r_velocity[:, 2:3], -1.0, 1.0))
    root_step = rot.qrot(r_rot[1:], g[1:, 0] - g[:-1, 0])[:, jnp.array([0, 2])]
    root_y = g[:, 0, 1:2]
    centred = g - g[:, :1] * jnp.array([1.0, 0.0, 1.0], g.dtype)
    ric = rot.qrot(r_rot[:, None], centred)[:, 1:].reshape(g.shape[0], -1)
    local_vel = rot.qrot(r_rot[:-1, None], g[1:] - g[:-1]).reshape(g.shape[0] - 1, -1)
    return jnp.concatenate(
        [yaw_rate, root_step, root_y[:-1], ric[:-1], cont6d[:-1], local_vel, foot_contacts(g)],
        axis=-1,
    )


@partial(jax.jit, static_argnames=("mode",))
def encode(joints: Array, mode: str = "reference", length: Array | int | None = None) -> Array:
    """Joints (T, 22, 3) in metres, Y up -> features (T-1, 263).

    With `length` (valid frames, <= T) the clip may be padded; rows at or after length-1 are 0.
    """
    _check_mode(mode)
    joints = jnp.asarray(joints, jnp.float32)
    n = joints.shape[0]
    length = n if length is None else length
    g = canonicalize(joints, mode, length)
    feats = _encode_canonical(g, mode, length)
    valid = jnp.arange(n - 1) < (jnp.asarray(length) - 1)
    return jnp.where(valid[:, None], feats, 0.0)


@partial(jax.jit, static_argnames=("mode",))
@partial(jax.jit, static_argnames=("mode",))
def encode_batch(joints: Array, lengths: Array, mode: str = "reference") -> tuple[Array, Array]:
    """Padded clips (B, T, 22, 3) with lengths (B,) -> features (B, T-1, 263) and mask (B, T-1)."""
    feats = jax.vmap(lambda j, n: encode(j, mode, n))(joints, lengths)
    mask = jnp.arange(joints.shape[1] - 1)[None, :] < (lengths[:, None] - 1)
    return feats, mask


def root_rotation_and_position(features: Array) -> tuple[Array, Array]:
    """Heading quaternions (..., T, 4) and root positions (..., T, 3) from features (..., T, 263).

    The heading of row t uses the yaw rates of rows 0..t-1, the root XZ step of row t-1 is
    rotated by the inverse heading of t and accumulated; y is the stored root height.
    """
    yaw_rate = features[..., LAYOUT.root_rot_velocity][..., 0]
    half_angle = jnp.cumsum(yaw_rate, axis=-1) - yaw_rate  # exclusive cumsum
    heading = rot.yaw_quat(half_angle)
    lin = features[..., LAYOUT.root_linear_velocity]
    zeros = jnp.zeros_like(lin[..., :1, :])
    step_xz = jnp.concatenate([zeros, lin[..., :-1, :]], axis=-2)
    step = jnp.stack([step_xz[..., 0], jnp.zeros_like(step_xz[..., 0]), step_xz[..., 1]], axis=-1)
    root = jnp.cumsum(rot.qrot(rot.qinv(heading), step), axis=-2)
    root = root.at[..., 1].set(features[..., LAYOUT.root_height][..., 0])
    return heading, root


@jax.jit
def decode(features: Array, mask: Array | None = None) -> Array:
    """Features (..., T, 263) -> joints (..., T, 22, 3) from the ric slice (recover_from_ric).

    Rows where `mask` is False come back as zeros. Both modes decode the same way.
    """
    features = jnp.asarray(features, jnp.float32)
    heading, root = root_rotation_and_position(features)
    ric = features[..., LAYOUT.ric].reshape(features.shape[:-1] + (topo.NUM_JOINTS - 1, 3))
    body = rot.qrot(rot.qinv(heading)[..., None, :], ric)
    body = body + (root * jnp.array([1.0, 0.0, 1.0], root.dtype))[..., None, :]
    joints = jnp.concatenate([root[..., None, :], body], axis=-2)
    if mask is not None:
        joints = jnp.where(mask[..., None, None], joints, 0.0)
    return joints


@partial(jax.jit, static_argnames=("mode",))
def decode_rotations(
    features: Array, mode: str = "reference", offsets: Array = topo.TARGET_OFFSETS
) -> Array:
    """Features -> joints by forward kinematics of the rot6d slice (recover_from_rot)."""
    _check_mode(mode)
    features = jnp.asarray(features, jnp.float32)
    heading, root = root_rotation_and_position(features)
    d6 = features[..., LAYOUT.rot6d].reshape(features.shape[:-1] + (topo.NUM_JOINTS - 1, 6))
    mats = jnp.concatenate(
        [rot.quat_to_matrix(heading)[..., None, :, :], rot.cont6d_to_matrix(d6)], axis=-3
    )
    return kin.forward_kinematics_matrices(
        mats, root, offsets, topo.rotation_parents(mode == "corrected")
    )


def restore_dropped_frame(joints: Array, features: Array) -> Array:
    """Rebuild the frame that `new_joints` files lack (they keep T-1 of the T processed frames).

    The last feature row's local velocity is the step from the last kept frame to the dropped
    one, in the heading frame of the last row: dropped = last + inv(heading) * velocity.
    Encoding the returned (T, 22, 3) clip reproduces all T-1 released feature rows.
    """
    heading, _ = root_rotation_and_position(features)
    vel = features[-1, LAYOUT.local_velocity].reshape(topo.NUM_JOINTS, 3)
    extra = joints[-1] + rot.qrot(rot.qinv(heading[-1])[None, :], vel)
    return jnp.concatenate([joints, extra[None]], axis=0)


def mirror_features(features: Array) -> Array:
    """Left/right mirror in feature space (x negated, joints swapped): an involution.

    Exact for the reference pipeline with a symmetric target skeleton; the released 'M' files
    differ slightly because the target skeleton is asymmetric.
    """
    perm = topo.mirror_joint_permutation()
    f = features
    out = [-f[..., 0:1], -f[..., 1:2], f[..., 2:4]]
    ric = f[..., LAYOUT.ric].reshape(f.shape[:-1] + (21, 3))[..., perm[1:] - 1, :]
    out.append((ric * jnp.array([-1.0, 1.0, 1.0])).reshape(f.shape[:-1] + (63,)))
    d6 = f[..., LAYOUT.rot6d].reshape(f.shape[:-1] + (21, 6))[..., perm[1:] - 1, :]
    out.append((d6 * jnp.array([1.0, -1.0, -1.0, -1.0, 1.0, 1.0])).reshape(f.shape[:-1] + (126,)))
    vel = f[..., LAYOUT.local_velocity].reshape(f.shape[:-1] + (22, 3))[..., perm, :]
    out.append((vel * jnp.array([-1.0, 1.0, 1.0])).reshape(f.shape[:-1] + (66,)))
    fc = f[..., LAYOUT.foot_contact]
    out.append(jnp.concatenate([fc[..., 2:4], fc[..., 0:2]], axis=-1))
    return jnp.concatenate(out, axis=-1)


def mirror_joints(joints: Array) -> Array:
    """Reflect x and swap left/right joint indices (the HumanML3D 'M' augmentation)."""
    return (joints * jnp.array([-1.0, 1.0, 1.0]))[..., topo.mirror_joint_permutation(), :]
