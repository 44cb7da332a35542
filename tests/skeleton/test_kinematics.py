"""Forward/inverse kinematics on the HumanML3D skeleton, against the real shared clips."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax.skeleton import kinematics as kin
from bmocap_jax.skeleton import rotations as rot
from bmocap_jax.skeleton import topology as topo


@pytest.fixture(scope="module")
def real_joints(humanml3d_samples):
    return {
        cid: np.load(humanml3d_samples / "new_joints" / f"{cid}.npy")
        for cid in ("000000", "012314")
    }


def test_topology_constants_consistent():
    assert len(topo.PARENTS) == len(topo.JOINT_NAMES) == topo.NUM_JOINTS == 22
    for chain in topo.KINEMATIC_CHAINS:
        for a, b in zip(chain[:-1], chain[1:]):
            assert topo.PARENTS[b] == a
    np.testing.assert_allclose(np.linalg.norm(topo.RAW_OFFSETS[1:], axis=-1), 1.0)
    assert abs(topo.TARGET_BONE_LENGTHS[[5, 8]].sum() - 0.815831) < 1e-6
    assert abs(topo.TARGET_BONE_LENGTHS.sum() - 4.393456) < 2e-6
    perm = topo.mirror_joint_permutation()
    assert (perm[perm] == np.arange(22)).all()


def test_released_joints_have_target_bone_lengths(real_joints):
    for joints in real_joints.values():
        lengths = np.asarray(kin.bone_lengths(joints))
        np.testing.assert_allclose(
            lengths[:, 1:],
            np.broadcast_to(topo.TARGET_BONE_LENGTHS[1:], lengths[:, 1:].shape),
            atol=2e-6,
        )


@pytest.mark.parametrize("hierarchical", [False, True])
def test_ik_then_fk_is_exact_on_target_skeleton(real_joints, hierarchical):
    frames = topo.rotation_parents(hierarchical)

    @jax.jit  # one program per clip length, not one per operation
    def round_trip(joints):
        root = rot.qbetween(
            kin.forward_from_across(kin.across_vector(joints)), jnp.array([0.0, 0.0, 1.0])
        )
        local = kin.inverse_kinematics(joints, root, frames)
        back = kin.forward_kinematics(local, joints[:, 0], topo.TARGET_OFFSETS, frames)
        mats = kin.forward_kinematics_matrices(
            rot.quat_to_matrix(local), joints[:, 0], topo.TARGET_OFFSETS, frames
        )
        return back, mats

    for joints in real_joints.values():
        back, mats = round_trip(joints)
        np.testing.assert_allclose(back, joints, atol=2e-5)  # float32 along 5-bone chains
        np.testing.assert_allclose(mats, joints, atol=2e-5)


@pytest.mark.parametrize("hierarchical", [False, True])
def test_ik_equals_the_reference_chain_loop(real_joints, hierarchical):
    """The closed form (local_k = inv(G_frame_parent) G_k) against the reference's loop, which
    accumulates R along each chain, on real clips with a turning root rotation."""
    frames = topo.rotation_parents(hierarchical)
    joints = real_joints["012314"][:40]
    root = rot.qbetween(kin.forward_from_across(kin.across_vector(joints)),
                        jnp.array([0.0, 0.0, 1.0]))
    def qmul(q, r):  # float64 numpy Hamilton product
        w1, x1, y1, z1 = np.moveaxis(q, -1, 0)
        w2, x2, y2, z2 = np.moveaxis(r, -1, 0)
        return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                         w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                         w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                         w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=-1)

    conj = np.array([1.0, -1.0, -1.0, -1.0])
    glob = np.asarray(kin.global_bone_rotations(joints), np.float64)
    acc = [np.asarray(root, np.float64)] + [None] * 21
    loop = [acc[0]] + [None] * 21
    for k in range(1, 22):
        loop[k] = qmul(acc[frames[k]] * conj, glob[:, k])
        acc[k] = qmul(acc[frames[k]], loop[k])
    frame_rot = np.concatenate([np.asarray(root, np.float64)[:, None], glob[:, 1:]], axis=1)
    exact = np.concatenate(
        [frame_rot[:, :1], qmul(frame_rot[:, list(frames[1:])] * conj, glob[:, 1:])], axis=1)
    local = kin.inverse_kinematics(joints, root, frames)
    np.testing.assert_allclose(local, exact, atol=1e-6)
    # the loop's accumulated R_k is G_k times the squared norms of its ancestors: its own
    # float error doubles with each level (1e-5 at the wrists), the closed form's does not
    np.testing.assert_allclose(local, np.stack(loop, axis=1), atol=3e-5)


def test_fk_identity_gives_rest_pose():
    local = rot.identity_quat((22,))
    joints = np.asarray(kin.forward_kinematics(local, jnp.zeros(3)))
    # rest pose: each joint = parent + rest direction * target length
    for k in range(1, 22):
        np.testing.assert_allclose(
            joints[k] - joints[topo.PARENTS[k]], topo.TARGET_OFFSETS[k], atol=1e-6
        )


def test_reference_chains_are_relative_to_root_not_spine3(real_joints):
    """Rotating spine3's frame changes collar locals only in the hierarchical convention."""
    joints = real_joints["012314"][:5]
    root = rot.identity_quat((5,))
    flat = np.asarray(kin.inverse_kinematics(joints, root, topo.rotation_parents(False)))
    hier = np.asarray(kin.inverse_kinematics(joints, root, topo.rotation_parents(True)))
    glob = np.asarray(kin.global_bone_rotations(joints))
    np.testing.assert_allclose(
        flat[:, 13], glob[:, 13], atol=1e-6
    )  # root identity: local == global
    assert np.abs(hier[:, 13] - glob[:, 13]).max() > 1e-3


def test_set_bone_lengths_equals_ik_fk_and_uniform_skeleton_scale(real_joints):
    joints = real_joints["000000"][:10]
    new_lengths = topo.TARGET_BONE_LENGTHS * 1.3
    direct = np.asarray(kin.set_bone_lengths(joints, new_lengths))
    frames = topo.rotation_parents(False)
    local = kin.inverse_kinematics(joints, rot.identity_quat((10,)), frames)
    via_rot = kin.forward_kinematics(
        local, joints[:, 0], topo.RAW_OFFSETS * new_lengths[:, None], frames
    )
    np.testing.assert_allclose(direct, via_rot, atol=5e-6)
    scaled = joints * 0.5
    uni = np.asarray(kin.uniform_skeleton(scaled))
    np.testing.assert_allclose(uni[:, 0], joints[:, 0], atol=2e-6)  # root trajectory rescaled by 2
    np.testing.assert_allclose(uni, joints, atol=1e-5)


# ---------------------------------------------------------------------------------------------
# The general forward kinematics and the two-bone IK
# ---------------------------------------------------------------------------------------------


def numpy_quat_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit (w, x, y, z) -> (..., 3, 3), written out here."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def numpy_tree_fk(quats, trans, parents, frame_parents):
    """acc_k = acc_{frame_parents[k]} R_k; joint_k = joint_{parents[k]} + acc_k t_k (float64)."""
    mats = numpy_quat_matrix(quats.astype(np.float64))
    acc = np.empty_like(mats)
    pos = np.empty(trans.shape)
    acc[:, 0], pos[:, 0] = mats[:, 0], trans[:, 0]
    for k in range(1, len(parents)):
        acc[:, k] = acc[:, frame_parents[k]] @ mats[:, k]
        pos[:, k] = pos[:, parents[k]] + np.einsum("tij,tj->ti", acc[:, k], trans[:, k])
    return pos


def random_tree(rng, num):
    parents = [-1] + [int(rng.integers(0, k)) for k in range(1, num)]
    frame_parents = [-1] + [
        int(rng.choice([parents[k], 0, rng.integers(0, k)])) for k in range(1, num)
    ]
    return parents, frame_parents


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tree_fk_matches_numpy_on_a_random_hierarchy(seed):
    rng = np.random.default_rng(seed)
    num, frames = 40, 5
    parents, frame_parents = random_tree(rng, num)
    q = rng.normal(size=(frames, num, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    trans = rng.normal(size=(frames, num, 3))
    for fp in (None, frame_parents):
        want = numpy_tree_fk(q, trans, parents, parents if fp is None else fp)
        fk = jax.jit(lambda q, t, fp=fp: kin.tree_forward_kinematics(q, t, parents, fp))
        got = np.asarray(fk(jnp.asarray(q, jnp.float32), jnp.asarray(trans, jnp.float32)))
        assert got.shape == (frames, num, 3)
        np.testing.assert_allclose(got, want, atol=5e-5)
    # frame parents matter: the two conventions give different joints here
    assert (
        np.abs(
            numpy_tree_fk(q, trans, parents, parents)
            - numpy_tree_fk(q, trans, parents, frame_parents)
        ).max()
        > 1e-2
    )


def reference_fk(local, root, offsets, frame_parents, parents, use_root_rotation=True):
    """The 22-joint FK as it was before it was built on tree_forward_kinematics (a joint loop)."""
    num = local.shape[-2]
    offsets = jnp.broadcast_to(jnp.asarray(offsets, local.dtype), local.shape[:-1] + (3,))
    acc, pos = [None] * num, [None] * num
    acc[0] = (
        local[..., 0, :] if use_root_rotation else rot.identity_quat(local.shape[:-2], local.dtype)
    )
    pos[0] = root
    for k in range(1, num):
        acc[k] = rot.qmul(acc[frame_parents[k]], local[..., k, :])
        pos[k] = rot.qrot(acc[k], offsets[..., k, :]) + pos[parents[k]]
    return jnp.stack(pos, axis=-2)


@pytest.mark.parametrize("hierarchical", [False, True])
@pytest.mark.parametrize("use_root_rotation", [True, False])
def test_fk_is_bit_identical_to_the_joint_loop(real_joints, hierarchical, use_root_rotation):
    joints = real_joints["012314"]
    frames = topo.rotation_parents(hierarchical)
    root = rot.qbetween(
        kin.forward_from_across(kin.across_vector(joints)), jnp.array([0.0, 0.0, 1.0])
    )
    local = kin.inverse_kinematics(joints, root, frames)
    offsets = topo.RAW_OFFSETS * (topo.TARGET_BONE_LENGTHS * 1.1)[:, None]
    args = (local, joints[:, 0], offsets, frames, topo.PARENTS, use_root_rotation)
    np.testing.assert_array_equal(
        np.asarray(kin.forward_kinematics(*args)), np.asarray(reference_fk(*args))
    )


def leg_case(seed, n=200):
    rng = np.random.default_rng(seed)
    upper, lower = np.float32(0.42), np.float32(0.39)
    root = rng.normal(size=(n, 3)).astype(np.float32)
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    dist = rng.uniform(abs(upper - lower) + 2e-3, upper + lower - 2e-3, (n, 1))
    target = (root + dist * direction).astype(np.float32)
    pole = rng.normal(size=(n, 3)).astype(np.float32)
    return root, target, upper, lower, pole


def test_two_bone_ik_reaches_reachable_targets_with_bone_lengths():
    root, target, upper, lower, pole = leg_case(0)
    mid, end = (np.asarray(a) for a in kin.two_bone_ik(root, target, upper, lower, pole))
    np.testing.assert_allclose(end, target, atol=2e-6)
    np.testing.assert_allclose(np.linalg.norm(mid - root, axis=-1), upper, atol=2e-6)
    np.testing.assert_allclose(np.linalg.norm(end - mid, axis=-1), lower, atol=2e-6)


def test_two_bone_ik_bends_toward_the_pole():
    root, target, upper, lower, pole = leg_case(1)
    axis = (target - root) / np.linalg.norm(target - root, axis=-1, keepdims=True)
    side = pole - np.sum(pole * axis, -1, keepdims=True) * axis  # pole across the root-target line
    for sign in (1.0, -1.0):
        mid, _ = kin.two_bone_ik(root, target, upper, lower, sign * pole)
        offset = np.asarray(mid) - root
        bend = offset - np.sum(offset * axis, -1, keepdims=True) * axis
        along = np.sum(bend * side, -1) * sign
        assert (along > 0).all()
        # the knee lies in the plane of the line and the pole: no sideways component
        normal = np.cross(axis, side)
        assert np.abs(np.sum(bend * normal, -1)).max() < 1e-5


def test_two_bone_ik_stops_short_of_unreachable_targets():
    upper, lower = np.float32(0.4), np.float32(0.3)
    root = np.zeros((2, 3), np.float32)
    target = np.array([[0.0, -2.0, 0.0], [0.0, -0.01, 0.0]], np.float32)  # too far, too near
    mid, end = (
        np.asarray(a)
        for a in kin.two_bone_ik(root, target, upper, lower, np.array([0.0, 0.0, 1.0]))
    )
    np.testing.assert_allclose(end[0], [0.0, -(0.7 - 1e-4), 0.0], atol=1e-6)  # straight leg
    np.testing.assert_allclose(end[1], [0.0, -(0.1 + 1e-3), 0.0], atol=1e-6)  # fully folded
    np.testing.assert_allclose(np.linalg.norm(mid - root, axis=-1), upper, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(end - mid, axis=-1), lower, atol=1e-5)


def test_tree_fk_rejects_children_listed_before_their_parents():
    q, t = rot.identity_quat((3,)), jnp.zeros((3, 3))
    with pytest.raises(ValueError, match="parents"):
        kin.tree_forward_kinematics(q, t, [-1, 2, 0])
    with pytest.raises(ValueError, match="frame_parents"):
        kin.tree_forward_kinematics(q, t, [-1, 0, 1], [-1, 0, 2])
