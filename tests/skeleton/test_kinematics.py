"""Forward/inverse kinematics on the HumanML3D skeleton, against the real shared clips."""

import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax.skeleton import kinematics as kin
from bmocap_jax.skeleton import rotations as rot
from bmocap_jax.skeleton import topology as topo


@pytest.fixture(scope="module")
def real_joints(humanml3d_samples):
    return {cid: np.load(humanml3d_samples / "new_joints" / f"{cid}.npy") for cid in ("000000", "012314")}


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
        np.testing.assert_allclose(lengths[:, 1:], np.broadcast_to(topo.TARGET_BONE_LENGTHS[1:], lengths[:, 1:].shape), atol=2e-6)


@pytest.mark.parametrize("hierarchical", [False, True])
def test_ik_then_fk_is_exact_on_target_skeleton(real_joints, hierarchical):
    frames = topo.rotation_parents(hierarchical)
    for joints in real_joints.values():
        root = rot.qbetween(kin.forward_from_across(kin.across_vector(joints)), jnp.array([0.0, 0.0, 1.0]))
        local = kin.inverse_kinematics(joints, root, frames)
        back = kin.forward_kinematics(local, joints[:, 0], topo.TARGET_OFFSETS, frames)
        np.testing.assert_allclose(back, joints, atol=2e-5)  # float32 along 5-bone chains
        mats = kin.forward_kinematics_matrices(rot.quat_to_matrix(local), joints[:, 0], topo.TARGET_OFFSETS, frames)
        np.testing.assert_allclose(mats, joints, atol=2e-5)


def test_fk_identity_gives_rest_pose():
    local = rot.identity_quat((22,))
    joints = np.asarray(kin.forward_kinematics(local, jnp.zeros(3)))
    # rest pose: each joint = parent + rest direction * target length
    for k in range(1, 22):
        np.testing.assert_allclose(joints[k] - joints[topo.PARENTS[k]], topo.TARGET_OFFSETS[k], atol=1e-6)


def test_reference_chains_are_relative_to_root_not_spine3(real_joints):
    """Rotating spine3's frame changes collar locals only in the hierarchical convention."""
    joints = real_joints["012314"][:5]
    root = rot.identity_quat((5,))
    flat = np.asarray(kin.inverse_kinematics(joints, root, topo.rotation_parents(False)))
    hier = np.asarray(kin.inverse_kinematics(joints, root, topo.rotation_parents(True)))
    glob = np.asarray(kin.global_bone_rotations(joints))
    np.testing.assert_allclose(flat[:, 13], glob[:, 13], atol=1e-6)  # root identity: local == global
    assert np.abs(hier[:, 13] - glob[:, 13]).max() > 1e-3


def test_set_bone_lengths_equals_ik_fk_and_uniform_skeleton_scale(real_joints):
    joints = real_joints["000000"][:10]
    new_lengths = topo.TARGET_BONE_LENGTHS * 1.3
    direct = np.asarray(kin.set_bone_lengths(joints, new_lengths))
    frames = topo.rotation_parents(False)
    local = kin.inverse_kinematics(joints, rot.identity_quat((10,)), frames)
    via_rot = kin.forward_kinematics(local, joints[:, 0], topo.RAW_OFFSETS * new_lengths[:, None], frames)
    np.testing.assert_allclose(direct, via_rot, atol=5e-6)
    scaled = joints * 0.5
    uni = np.asarray(kin.uniform_skeleton(scaled))
    np.testing.assert_allclose(uni[:, 0], joints[:, 0], atol=2e-6)  # root trajectory rescaled by 2
    np.testing.assert_allclose(uni, joints, atol=1e-5)
