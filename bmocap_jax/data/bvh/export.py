"""Joints (T, 22, 3) or features (T, 263) -> BVH on the HumanML3D target skeleton.

Rotations come from `kinematics.swing_inverse_kinematics` and are written as Euler angles made
continuous over time; see docs/data_io.md, "Exporting BVH".
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.data.bvh.convert import bucket_frames, load_motion
from bmocap_jax.data.bvh.format import Bvh, BvhJoint, format_bvh, write_bvh
from bmocap_jax.data.bvh.limits import positive_finite
from bmocap_jax.data.bvh.motion import TARGET_FPS
from bmocap_jax.data.bvh.units import UNITS
from bmocap_jax.errors import DataError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.skeleton import kinematics as kin
from bmocap_jax.skeleton import rotations as rot
from bmocap_jax.skeleton import topology as topo

# End Site length (metres) along each leaf joint's rest direction; 0.05 for the others.
_LEAF_END = {
    "left_foot": 0.05,
    "right_foot": 0.05,
    "head": 0.10,
    "left_wrist": 0.08,
    "right_wrist": 0.08,
}


def _export_nodes() -> list[tuple[str, int, int | None, int]]:
    """[(name, parent node, joint index or None, rotation bone (-1 root frame))].

    A joint index of None marks a zero-offset link: each bone leaving a branching joint (pelvis,
    spine3) gets its own rotation, as the CMU files do with LHipJoint and lowerneck.
    """
    children: dict[int, list[int]] = {}
    for j in range(1, topo.NUM_JOINTS):
        children.setdefault(topo.PARENTS[j], []).append(j)
    nodes: list[tuple[str, int, int | None, int]] = [("pelvis", -1, 0, -1)]

    def add(joint: int, parent_node: int) -> None:
        kids = children.get(joint, [])
        if len(kids) > 1:  # branching: the joint keeps its parent's rotation, links carry bones
            me = len(nodes)
            nodes.append((topo.JOINT_NAMES[joint], parent_node, joint, joint))
            for k in kids:
                link = len(nodes)
                nodes.append((f"{topo.JOINT_NAMES[joint]}_to_{topo.JOINT_NAMES[k]}", me, None, k))
                add(k, link)
            return
        me = len(nodes)
        nodes.append((topo.JOINT_NAMES[joint], parent_node, joint, kids[0] if kids else joint))
        for k in kids:
            add(k, me)

    for k in children[0]:
        link = len(nodes)
        nodes.append((f"pelvis_to_{topo.JOINT_NAMES[k]}", 0, None, k))
        add(k, link)
    return nodes


def root_frame(joints: jax.Array) -> jax.Array:
    """(T, 4) body frame: x from right hip to left hip, y toward spine1, z = x cross y."""
    idx = topo.JOINT_INDEX
    x = rot.normalize(joints[:, idx["left_hip"]] - joints[:, idx["right_hip"]])
    up = joints[:, idx["spine1"]] - joints[:, idx["pelvis"]]
    z = rot.normalize(rot.cross(x, up))
    y = rot.cross(z, x)
    return rot.qfix(rot.matrix_to_quat(jnp.stack([x, y, z], axis=-1)), axis=0)


def continuous_euler(angles: np.ndarray) -> np.ndarray:
    """Make Tait-Bryan angles (T, ..., 3) radians continuous over time.

    Each frame takes whichever of the two equivalent triples (a, b, c) and (a+pi, pi-b, c+pi),
    shifted by whole turns, is nearest the previous frame (an "Euler filter").
    """
    out = np.array(angles, np.float64)
    two_pi = 2.0 * np.pi
    for t in range(1, out.shape[0]):
        prev = out[t - 1]
        a = out[t]
        alt = np.stack([a[..., 0] + np.pi, np.pi - a[..., 1], a[..., 2] + np.pi], axis=-1)
        best = None
        for cand in (a, alt):
            cand = cand + two_pi * np.round((prev - cand) / two_pi)
            dist = np.sum((cand - prev) ** 2, axis=-1, keepdims=True)
            best = (
                (cand, dist)
                if best is None
                else (np.where(dist < best[1], cand, best[0]), np.minimum(dist, best[1]))
            )
        out[t] = best[0]
    return out


def _as_joints(motion: np.ndarray, where: str) -> np.ndarray:
    motion = np.asarray(motion)
    if motion.ndim >= 1 and motion.shape[0] < 1:
        raise DataError(f"{where}: no frames")
    if motion.ndim == 2 and motion.shape[1] == codec.FEATURE_DIM:
        if not np.isfinite(motion).all():
            raise DataError(f"{where}: non-finite feature values")
        return np.asarray(codec.decode(jnp.asarray(motion, jnp.float32)), np.float64)
    if motion.ndim == 3 and motion.shape[1:] == (topo.NUM_JOINTS, 3):
        if not np.isfinite(motion).all():
            raise DataError(f"{where}: non-finite joint positions")
        return motion.astype(np.float64)
    raise DataError(
        f"{where}: shape {motion.shape}, expected joints (T, 22, 3) "
        f"or features (T, {codec.FEATURE_DIM})"
    )


@partial(jax.jit, static_argnames=("order", "root_order"))
def _export_angles(joints: jax.Array, order: str, root_order: str) -> tuple[jax.Array, jax.Array]:
    """Joints (T, 22, 3) -> (joints on the target skeleton, Euler angles (T, nodes, 3) radians)."""
    j = kin.set_bone_lengths(joints, jnp.asarray(topo.TARGET_BONE_LENGTHS))
    acc = kin.accumulate_rotations(kin.swing_inverse_kinematics(j, root_frame(j)))
    nodes = _export_nodes()
    glob = acc[:, np.array([max(bone, 0) for _, _, _, bone in nodes])]  # root: bone -1 -> acc[:, 0]
    parent_glob = glob[:, np.array([max(parent, 0) for _, parent, _, _ in nodes])]
    local = rot.qmul(rot.qinv(parent_glob[:, 1:]), glob[:, 1:])
    local = rot.qfix(jnp.concatenate([glob[:, :1], local], axis=1), axis=0)
    angles = jnp.concatenate(
        [
            rot.quat_to_euler(local[:, :1], root_order.lower()),
            rot.quat_to_euler(local[:, 1:], order.lower()),
        ],
        axis=1,
    )
    return j, angles


def export_bvh(
    motion: np.ndarray,
    *,
    fps: float = TARGET_FPS,
    units: str = "m",
    order: str = "ZYX",
    root_order: str = "YXZ",
    where: str = "motion",
) -> str:
    """Joints (T, 22, 3) metres or features (T, 263) -> BVH text on the HumanML3D target skeleton.

    Bone directions are kept and lengths set to the target's (kinematics.set_bone_lengths);
    rotations come from `kinematics.swing_inverse_kinematics` (sign-continuous through
    rotations.qfix) and are written as Euler angles made continuous by `continuous_euler`;
    `order`/`root_order` are the channel orders (the root's yaw comes first by default, so
    turning never nears gimbal lock). `fps` must be finite and positive (ConfigError).
    """
    fps = positive_finite(fps, "fps")
    joints = _as_joints(motion, where)
    if units not in UNITS:
        raise DataError(f"unknown units {units!r}; use one of {', '.join(UNITS)}")
    for o in (order, root_order):
        if sorted(o.lower()) != ["x", "y", "z"]:
            raise DataError(f"Euler order must be a permutation of XYZ, got {o!r}")
    order, root_order = order.upper(), root_order.upper()
    n = joints.shape[0]
    pad = bucket_frames(n)
    padded = np.concatenate([joints, np.repeat(joints[-1:], pad - n, axis=0)]).astype(np.float32)
    j, angles = _export_angles(jnp.asarray(padded), order, root_order)
    angles = np.rad2deg(continuous_euler(np.asarray(angles, np.float64)[:n]))
    per_metre = 1.0 / UNITS[units]
    root_pos = np.asarray(j, np.float64)[:n, 0] * per_metre
    motion_table = np.concatenate([root_pos, angles.reshape(n, -1)], axis=1)
    hierarchy = _export_hierarchy(per_metre, order, root_order)
    return format_bvh(Bvh(hierarchy, motion_table, 1.0 / fps, where))


def _export_hierarchy(per_metre: float, order: str, root_order: str) -> list[BvhJoint]:
    """The exported nodes as BvhJoints in file order, End Sites after the leaf joints."""
    nodes = _export_nodes()
    parents = {parent for _, parent, _, _ in nodes}
    out: list[BvhJoint] = []
    index: dict[int, int] = {-1: -1}
    start = 0
    for i, (name, parent, joint, _) in enumerate(nodes):
        index[i] = len(out)
        if parent < 0:
            channels = (
                "Xposition",
                "Yposition",
                "Zposition",
                *(f"{a}rotation" for a in root_order),
            )
            offset = np.zeros(3)
        else:
            channels = tuple(f"{a}rotation" for a in order)
            offset = np.zeros(3) if joint is None else topo.TARGET_OFFSETS[joint] * per_metre
        out.append(BvhJoint(name, index[parent], np.asarray(offset, np.float64), channels, start))
        start += len(channels)
        if i not in parents and joint is not None:
            end = topo.RAW_OFFSETS[joint] * _LEAF_END.get(name, 0.05) * per_metre
            out.append(
                BvhJoint(f"{name}_End", index[i], np.asarray(end, np.float64), (), start, True)
            )
    return out


def export_bvh_file(
    src: str | Path,
    dst: str | Path,
    *,
    fps: float = TARGET_FPS,
    units: str = "m",
    order: str = "ZYX",
    root_order: str = "YXZ",
) -> np.ndarray:
    """Export a joints or features .npy file as a BVH file; returns the motion read."""
    fps = positive_finite(fps, "fps")
    motion = load_motion(src)
    text = export_bvh(
        motion, fps=fps, units=units, order=order, root_order=root_order, where=str(src)
    )
    write_bvh(dst, text)
    return motion
