"""The hierarchical local bone representation, spherical angles, bins and histograms."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bmocap_jax.skeleton import bones
from bmocap_jax.skeleton import topology as topo
from bmocap_jax.synthesis import coverage as cov

coverage_directions = jax.jit(bones.coverage_directions)


@pytest.fixture(scope="module")
def spec(prior):
    return prior.frame_spec


@pytest.fixture(scope="module")
def local(real_poses, spec):
    poses, _ = real_poses
    dirs, lengths = jax.jit(bones.to_local)(poses, spec)
    return np.asarray(dirs), np.asarray(lengths)


def test_round_trip_is_exact(real_poses, spec, local):
    poses, _ = real_poses
    dirs, lengths = local
    rebuilt = np.asarray(jax.jit(bones.to_global)(dirs, lengths, bones.torso_of(poses), spec))
    np.testing.assert_allclose(rebuilt, poses, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-6)


def test_lengths_are_limb_bone_lengths(real_poses, local):
    poses, _ = real_poses
    _, lengths = local
    for b, (p, c) in enumerate(bones.LIMB_BONES):
        np.testing.assert_allclose(
            lengths[:, b], np.linalg.norm(poses[:, p] - poses[:, c], axis=-1), rtol=1e-6
        )


def test_local_directions_invariant_to_rigid_motion(real_poses, spec, local):
    poses, _ = real_poses
    rotation = Rotation.from_rotvec([0.3, -1.1, 0.7])
    moved = (rotation.apply(poses.reshape(-1, 3)).reshape(poses.shape) + [0.5, -1.0, 2.0]).astype(
        np.float32
    )
    dirs, lengths = jax.jit(bones.to_local)(moved, spec)
    np.testing.assert_allclose(np.asarray(dirs), local[0], atol=2e-5)
    np.testing.assert_allclose(np.asarray(lengths), local[1], rtol=1e-5)


def test_torso_frames_are_rotations_with_prior_semantics(real_poses):
    poses, _ = real_poses
    frames = bones.torso_frames(bones.reflect(poses))
    for f in frames.values():
        f = np.asarray(f)
        np.testing.assert_allclose(
            np.einsum("nji,njk->nik", f, f), np.broadcast_to(np.eye(3), f.shape), atol=1e-5
        )
        np.testing.assert_allclose(np.linalg.det(f), 1.0, atol=1e-5)
    up = np.asarray(frames["up"])[0]
    q = np.asarray(bones.reflect(poses[0]))
    # axis 1 from the subject's left to its right, axis 2 down the spine.
    assert np.dot(up[:, 0], q[17] - q[16]) > 0 and np.dot(up[:, 1], q[0] - q[9]) > 0


def test_spherical_angles_and_bins():
    v = np.array(
        [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [-1.0, 0, 0], [-1.0, -1e-9, 0], [np.nan, 0, 0]],
        np.float32,
    )
    theta, phi = (np.degrees(np.asarray(a)) for a in bones.spherical_angles(v))
    np.testing.assert_allclose(theta[:4], [0, 90, 0, 180], atol=1e-5)
    np.testing.assert_allclose(phi[:4], [0, 0, 90, 0], atol=1e-5)
    tb, pb, finite = (np.asarray(a) for a in bones.angle_bins(v))
    # floor((theta + 180) / 3), floor((phi + 90) / 3): +180 exactly -> last bin 120; +90 -> 60.
    np.testing.assert_array_equal(tb[:5], [60, 90, 60, 120, 0])
    np.testing.assert_array_equal(pb[:5], [30, 30, 60, 30, 30])
    np.testing.assert_array_equal(finite, [True] * 5 + [False])


def test_histograms_count_every_pose_at_its_bin(real_poses, spec):
    poses, _ = real_poses
    hist = cov.bone_histograms(poses[:50], spec)  # the jitted, chunked bones.bone_histograms
    assert hist.shape == (21, 121, 61)
    np.testing.assert_array_equal(hist.sum(axis=(1, 2)), 50)
    dirs = np.asarray(coverage_directions(poses, spec))[:50]
    # Hand-binned forearm (bone 21 = right_elbow->right_wrist, index 20) directions.
    theta = np.degrees(np.arctan2(dirs[:, 20, 1], dirs[:, 20, 0]))
    phi = np.degrees(np.arctan2(dirs[:, 20, 2], np.hypot(dirs[:, 20, 0], dirs[:, 20, 1])))
    expected = np.zeros((121, 61), np.int64)
    np.add.at(
        expected, (np.floor((theta + 180) / 3).astype(int), np.floor((phi + 90) / 3).astype(int)), 1
    )
    np.testing.assert_array_equal(hist[20], expected)
    masked = np.asarray(cov._histogram_chunk(poses[:50], np.arange(50) < 20, spec))
    np.testing.assert_array_equal(masked.sum(axis=(1, 2)), 20)
    np.testing.assert_array_equal(masked[20], cov.bone_histograms(poses[:20], spec)[20])


def test_coverage_directions_use_child_minus_parent(real_poses, spec, local):
    poses, _ = real_poses
    dirs = np.asarray(coverage_directions(poses, spec))
    # Limb bones: minus the local prior direction. Torso bones: heading frame, y up.
    np.testing.assert_allclose(dirs[:, 19 - 1], -local[0][:, 2], atol=1e-6)  # right_elbow: B2
    spine = dirs[:, 3 - 1]  # pelvis->spine1 points up in the heading frame
    assert (spine[:, 1] > 0.5).all() and spine[:, 1].mean() > 0.9
    # Heading frame: a yaw of the whole pose leaves the torso-bone directions unchanged.
    yaw = Rotation.from_euler("y", 130.0, degrees=True)
    turned = yaw.apply(poses.reshape(-1, 3)).reshape(poses.shape).astype(np.float32)
    np.testing.assert_allclose(np.asarray(coverage_directions(turned, spec)), dirs, atol=1e-4)


def test_rotate_about_local_axis():
    v = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], np.float32)
    out = np.asarray(
        bones.rotate_about_local_axis(v, np.array([2, 0, 0]), np.array([np.pi / 2, np.pi / 2, 1.0]))
    )
    np.testing.assert_allclose(out, [[-1.0, 0, 0], [0, 0, 1.0], [1.0, 0, 0]], atol=1e-6)


def test_tables_are_consistent():
    assert len(bones.LIMB_BONES) == 13 and len(bones.COVERAGE_LIMB) == 21
    assert sorted(b for b in bones.COVERAGE_LIMB if b >= 0) == list(range(13))
    torso_bones = [topo.bone_name(c) for (_, c), b in zip(topo.BONES, bones.COVERAGE_LIMB) if b < 0]
    assert torso_bones == [
        "pelvis->left_hip",
        "pelvis->right_hip",
        "pelvis->spine1",
        "spine1->spine2",
        "spine2->spine3",
        "spine3->neck",
        "spine3->left_collar",
        "spine3->right_collar",
    ]
