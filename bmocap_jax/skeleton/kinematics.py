"""Forward and inverse kinematics (pure jnp, any leading batch axes).

`tree_forward_kinematics` takes any hierarchy; the rest default to the HumanML3D skeleton: entry
0 is the root rotation, entry k the local rotation of the bone ending at joint k relative to the
accumulated rotation of `frame_parents[k]` (`topology.rotation_parents`), its rest direction
`topology.RAW_OFFSETS[k]` (so the IK is swing only). `two_bone_ik` solves a limb analytically.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.skeleton import rotations as rot
from bmocap_jax.skeleton import topology as topo

Array = jax.Array

UP = np.array([0.0, 1.0, 0.0], np.float32)
FORWARD = np.array([0.0, 0.0, 1.0], np.float32)


def bone_vectors(joints: Array, parents: Sequence[int] = topo.PARENTS) -> Array:
    """(..., J, 3) -> (..., J, 3): joint minus parent joint; row 0 is zero."""
    joints = jnp.asarray(joints)
    parent_idx = np.array([max(p, 0) for p in parents])
    vec = joints - joints[..., parent_idx, :]
    return vec.at[..., 0, :].set(0.0)


def bone_lengths(joints: Array, parents: Sequence[int] = topo.PARENTS) -> Array:
    """(..., J, 3) -> (..., J): length of the bone ending at each joint (0 for the root)."""
    return jnp.linalg.norm(bone_vectors(joints, parents), axis=-1)


def across_vector(
    joints: Array, face_joints: Sequence[int] = topo.FACE_JOINTS, quirk: bool = False
) -> Array:
    """Body 'across' (left-to-right) vector from hips and shoulders, (..., 3), not normalised.

    face_joints are (right hip, left hip, right shoulder, left shoulder). With quirk=True the hip
    term enters with the opposite sign, as in the reference per-frame IK (the released data).
    """
    r_hip, l_hip, r_sdr, l_sdr = face_joints
    hips = joints[..., r_hip, :] - joints[..., l_hip, :]
    if quirk:
        hips = -hips
    return hips + (joints[..., r_sdr, :] - joints[..., l_sdr, :])


def forward_from_across(across: Array) -> Array:
    """Unnormalised forward = up x unit(across) (its length is the horizontal part of across)."""
    return rot.cross(
        jnp.broadcast_to(jnp.asarray(UP, across.dtype), across.shape), rot.normalize(across)
    )


def heading_from_forward(forward: Array) -> Array:
    """Quaternion taking the (horizontal) forward direction onto +Z: world to heading frame."""
    target = jnp.broadcast_to(jnp.asarray(FORWARD, forward.dtype), forward.shape)
    return rot.qbetween(rot.normalize(forward), target)


def global_bone_rotations(joints: Array, raw_offsets: Array = topo.RAW_OFFSETS) -> Array:
    """(..., J, 3) -> (..., J, 4): for k >= 1 the minimal-arc rotation from the rest direction of
    bone k onto its observed direction (entry 0 is identity)."""
    vec = bone_vectors(joints)
    rest = jnp.broadcast_to(jnp.asarray(raw_offsets, joints.dtype), vec.shape)
    q = rot.qbetween(rest[..., 1:, :], rot.normalize(vec[..., 1:, :]))
    ident = rot.identity_quat(q.shape[:-2] + (1,), q.dtype)
    return jnp.concatenate([ident, q], axis=-2)


def inverse_kinematics(
    joints: Array,
    root_rotation: Array,
    frame_parents: Sequence[int] = topo.rotation_parents(False),
    raw_offsets: Array = topo.RAW_OFFSETS,
) -> Array:
    """Joints (..., J, 3) and root rotations (..., 4) -> local rotations (..., J, 4).

    The reference loop takes local_k = inv(R) * G_k with R the accumulated rotation of the frame
    parent, and accumulates R_k = R * local_k, which is G_k itself (the minimal-arc rotation of
    bone k, `global_bone_rotations`); the root's R is the root rotation. So every local rotation
    is inv(G_frame_parent) * G_k, computed for all joints at once instead of a chain of 21
    dependent products: 2x faster, and more accurate (the loop's R_k carries the squared norms
    of its ancestors, a float error that doubles with each level of the chain).
    """
    glob = global_bone_rotations(joints, raw_offsets)
    root_rotation = jnp.broadcast_to(root_rotation, glob.shape[:-2] + (4,))
    frames = jnp.concatenate([root_rotation[..., None, :], glob[..., 1:, :]], axis=-2)
    parents = np.asarray([max(p, 0) for p in frame_parents[1:]])
    local = rot.qmul(rot.qinv(frames[..., parents, :]), glob[..., 1:, :])
    return jnp.concatenate([root_rotation[..., None, :], local], axis=-2)


def tree_forward_kinematics(
    rotations: Array,
    translations: Array,
    parents: Sequence[int],
    frame_parents: Sequence[int] | None = None,
) -> Array:
    """Forward kinematics over any hierarchy: rotations (..., J, 4), translations (..., J, 3).

    Joints are listed parents first (`parents[k] < k`, -1 for the root). Rotation k turns the
    bone that ends at joint k: acc_k = acc_{frame_parents[k]} * rotations_k (acc_0 = rotations_0)
    and joint_k = joint_{parents[k]} + acc_k translations_k, with joint_0 = translations_0.
    `frame_parents` defaults to `parents`. For a hierarchy whose joint rotations turn their
    children (BVH, SMPL), pass each joint its parent's rotation (identity at the root).
    """
    frame_parents = np.asarray(parents if frame_parents is None else frame_parents)
    parents = np.asarray(parents)
    later = np.arange(1, len(parents))
    for name, p in (("parents", parents), ("frame_parents", frame_parents)):
        if not ((p[1:] >= 0) & (p[1:] < later)).all():
            raise ValueError(f"{name}: every joint must come after its parent, the root first")
    batch = jnp.broadcast_shapes(rotations.shape[:-2], translations.shape[:-2])
    num = rotations.shape[-2]
    acc = jnp.broadcast_to(rotations, batch + (num, 4))
    pos = jnp.broadcast_to(translations, batch + (num, 3))
    depth = np.zeros(num, int)
    for k in range(1, num):
        depth[k] = 1 + max(depth[frame_parents[k]], depth[parents[k]])
    for d in range(1, depth.max(initial=0) + 1):
        ks = np.flatnonzero(
            depth == d
        )  # need only shallower joints; acc, pos at ks are still inputs
        acc = acc.at[..., ks, :].set(rot.qmul(acc[..., frame_parents[ks], :], acc[..., ks, :]))
        bone = rot.qrot(acc[..., ks, :], pos[..., ks, :])
        pos = pos.at[..., ks, :].set(bone + pos[..., parents[ks], :])
    return pos


def forward_kinematics(
    local_rotations: Array,
    root_position: Array,
    offsets: Array = topo.TARGET_OFFSETS,
    frame_parents: Sequence[int] = topo.rotation_parents(False),
    parents: Sequence[int] = topo.PARENTS,
    use_root_rotation: bool = True,
) -> Array:
    """Local rotations (..., J, 4) and root positions (..., 3) -> joints (..., J, 3).

    `tree_forward_kinematics` with the HumanML3D skeleton's defaults; offsets is (J, 3) or
    (..., J, 3): bone k's vector in the rest frame (length times rest direction).
    """
    root_position = jnp.asarray(root_position)
    offsets = jnp.asarray(offsets, local_rotations.dtype)
    batch = jnp.broadcast_shapes(
        local_rotations.shape[:-2], offsets.shape[:-2], root_position.shape[:-1]
    )
    offsets = jnp.broadcast_to(offsets, batch + local_rotations.shape[-2:-1] + (3,))
    root_position = jnp.broadcast_to(root_position, batch + (3,))
    translations = jnp.concatenate([root_position[..., None, :], offsets[..., 1:, :]], axis=-2)
    if not use_root_rotation:
        ident = rot.identity_quat(local_rotations.shape[:-2] + (1,), local_rotations.dtype)
        local_rotations = jnp.concatenate([ident, local_rotations[..., 1:, :]], axis=-2)
    return tree_forward_kinematics(local_rotations, translations, parents, frame_parents)


def forward_kinematics_matrices(
    local_matrices: Array,
    root_position: Array,
    offsets: Array = topo.TARGET_OFFSETS,
    frame_parents: Sequence[int] = topo.rotation_parents(False),
    parents: Sequence[int] = topo.PARENTS,
) -> Array:
    """As `forward_kinematics`, with local rotation matrices (..., J, 3, 3)."""
    num = local_matrices.shape[-3]
    offsets = jnp.broadcast_to(
        jnp.asarray(offsets, local_matrices.dtype), local_matrices.shape[:-2] + (3,)
    )
    acc = [None] * num
    pos = [None] * num
    acc[0] = local_matrices[..., 0, :, :]
    pos[0] = root_position
    for k in range(1, num):
        acc[k] = acc[frame_parents[k]] @ local_matrices[..., k, :, :]
        pos[k] = jnp.einsum("...ij,...j->...i", acc[k], offsets[..., k, :]) + pos[parents[k]]
    return jnp.stack(pos, axis=-2)


def set_bone_lengths(joints: Array, lengths: Array, root_position: Array | None = None) -> Array:
    """Keep every bone's direction and give it a new length (J,) or (..., J).

    Equal (up to rounding) to IK followed by FK with offsets `lengths * RAW_OFFSETS`, which is
    how the reference "uniform skeleton" step works; this direct form is cheaper and exact.
    """
    vec = bone_vectors(joints)
    unit = rot.normalize(vec[..., 1:, :])
    lengths = jnp.broadcast_to(jnp.asarray(lengths, joints.dtype), joints.shape[:-1])
    new_vec = unit * lengths[..., 1:, None]
    root = joints[..., 0, :] if root_position is None else root_position
    pos = [root]
    for k in range(1, joints.shape[-2]):
        pos.append(pos[topo.PARENTS[k]] + new_vec[..., k - 1, :])
    return jnp.stack(pos, axis=-2)


def leg_length(lengths: Array) -> Array:
    """The reference scale measure: the lengths of the bones ending at the right knee and ankle."""
    a, b = topo.LEG_LENGTH_BONES
    return lengths[..., a] + lengths[..., b]


def uniform_skeleton(joints: Array, target_lengths: Array = topo.TARGET_BONE_LENGTHS) -> Array:
    """The reference "uniform skeleton" step for one clip (T, J, 3).

    Scale the root trajectory by target leg length / source leg length (frame 0), then rebuild
    every frame with the target bone lengths, keeping bone directions.
    """
    src = bone_lengths(joints[0])
    scale = leg_length(jnp.asarray(target_lengths, joints.dtype)) / leg_length(src)
    return set_bone_lengths(joints, target_lengths, root_position=joints[:, 0] * scale)


def depth_levels(parents: Sequence[int] = topo.PARENTS) -> list[np.ndarray]:
    """Joints 1..J-1 grouped by depth in the tree (parents always in an earlier group)."""
    depth = [0] * len(parents)
    for k in range(1, len(parents)):
        depth[k] = depth[parents[k]] + 1
    return [
        np.array([k for k in range(1, len(parents)) if depth[k] == d])
        for d in range(1, max(depth) + 1)
    ]


def accumulate_rotations(local: Array, parents: Sequence[int] = topo.PARENTS) -> Array:
    """Local rotations (..., J, 4) -> rotations accumulated down the true hierarchy (0: root)."""
    parent_idx = np.array([max(p, 0) for p in parents])
    acc = jnp.broadcast_to(local[..., :1, :], local.shape)
    for ks in depth_levels(parents):
        acc = acc.at[..., ks, :].set(rot.qmul(acc[..., parent_idx[ks], :], local[..., ks, :]))
    return acc


def swing_inverse_kinematics(joints: Array, root_rotation: Array) -> Array:
    """Hierarchical swing-only IK: joints (..., J, 3), root rotations (..., 4) -> local (..., J, 4).

    Unlike `inverse_kinematics` (the reference's minimal arcs in world space, whose twist about
    each bone jumps when the body turns around), bone k's local rotation here is the minimal arc
    from its rest direction to its direction *seen in its parent bone's frame*, so rotations
    follow the body and stay small and continuous (what BVH export needs).
    `forward_kinematics(local, root, lengths * RAW_OFFSETS, frame_parents=PARENTS)` rebuilds the
    joints. Bones of equal depth are solved together (7 steps instead of 21).
    """
    parent_idx = np.array([max(p, 0) for p in topo.PARENTS])
    raw = jnp.asarray(topo.RAW_OFFSETS, joints.dtype)
    acc = jnp.broadcast_to(root_rotation[..., None, :], joints.shape[:-1] + (4,))
    local = acc
    for ks in depth_levels():
        ps = parent_idx[ks]
        seen = rot.qrot(rot.qinv(acc[..., ps, :]), joints[..., ks, :] - joints[..., ps, :])
        q = rot.qbetween(jnp.broadcast_to(raw[ks], seen.shape), rot.normalize(seen))
        local = local.at[..., ks, :].set(q)
        acc = acc.at[..., ks, :].set(rot.qmul(acc[..., ps, :], q))
    return local


def two_bone_ik(
    root: Array,
    target: Array,
    upper: float,
    lower: float,
    pole: Array,
    min_gap: float = 1e-3,
    max_gap: float = 1e-4,
) -> tuple[Array, Array]:
    """Analytic two-bone IK (hip-knee-ankle, shoulder-elbow-wrist): positions (..., 3).

    Returns (middle joint, end joint) for bones of lengths `upper` and `lower` from `root`
    toward `target`. The end reaches the target when its distance from the root lies within
    [|upper - lower| + min_gap, upper + lower - max_gap]; otherwise it stops on the line
    root -> target at the nearest such distance. The middle joint bends toward the part of
    `pole` perpendicular to that line.
    """
    d_vec = target - root
    dist = jnp.linalg.norm(d_vec, axis=-1, keepdims=True)
    u = d_vec / jnp.maximum(dist, 1e-6)
    d = jnp.clip(dist, abs(upper - lower) + min_gap, upper + lower - max_gap)
    x = (upper * upper - lower * lower + d * d) / (2.0 * d)
    h = jnp.sqrt(jnp.maximum(upper * upper - x * x, 0.0))
    p = pole - jnp.sum(pole * u, -1, keepdims=True) * u
    p = p / jnp.maximum(jnp.linalg.norm(p, axis=-1, keepdims=True), 1e-6)
    return root + x * u + h * p, root + d * u
