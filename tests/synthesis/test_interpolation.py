"""Pose-to-motion conversion: pairing by halves, IK -> SLERP -> FK."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from bmocap_jax.skeleton import kinematics as kin
from bmocap_jax.skeleton import rotations as rot
from bmocap_jax.synthesis import interpolation as interp


def test_pair_by_halves():
    np.testing.assert_array_equal(interp.pair_by_halves(4), [[0, 2], [1, 3]])
    np.testing.assert_array_equal(
        interp.pair_by_halves(5), [[0, 3], [1, 4], [2, 0]]
    )  # padded with pose 0
    np.testing.assert_array_equal(interp.pair_by_halves(1), [[0, 0]])
    assert interp.pair_by_halves(0).shape == (0, 2)
    pairs = interp.pairs_for_groups(np.array([7, 3, 7, 3, 3, 7, 7]))
    # group 3 = poses 1, 3, 4 -> (1, 4), (3, 1); group 7 = poses 0, 2, 5, 6 -> (0, 5), (2, 6)
    np.testing.assert_array_equal(pairs, [[1, 4], [3, 1], [0, 5], [2, 6]])


@pytest.fixture(scope="module")
def motion(clip_joints):
    tennis = clip_joints["012314"]
    start, end = tennis[:16], tennis[150:166]
    return start, end, np.asarray(interp.interpolate_pairs(start, end))


def test_endpoints_and_fixed_root(motion):
    start, end, m = motion
    assert m.shape == (16, interp.NUM_FRAMES, 22, 3)
    np.testing.assert_allclose(m[:, 0], start, atol=1e-5)
    target = np.asarray(
        kin.set_bone_lengths(end, kin.bone_lengths(start), root_position=start[:, 0])
    )
    np.testing.assert_allclose(m[:, -1], target, atol=1e-5)
    np.testing.assert_allclose(
        m[:, :, 0], np.broadcast_to(start[:, None, 0], m[:, :, 0].shape), atol=1e-6
    )
    assert np.abs(m[:, 32] - m[:, 0]).max() > 0.05  # the middle frame is really in between


def test_bone_lengths_constant(motion):
    start, _, m = motion
    lengths = np.asarray(kin.bone_lengths(m))
    np.testing.assert_allclose(
        lengths,
        np.broadcast_to(np.asarray(kin.bone_lengths(start))[:, None], lengths.shape),
        atol=1e-5,
    )


def test_rotations_are_unit_and_slerp_is_smooth(motion):
    start, end, m = motion
    ik = jax.jit(jax.vmap(interp.pose_rotations))
    q0, q1 = ik(start), ik(end)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(q0), axis=-1), 1.0, atol=1e-5)
    t = np.linspace(0, 1, interp.NUM_FRAMES, dtype=np.float32)
    q = np.asarray(
        rot.slerp(q0[:, None], q1[:, None], np.broadcast_to(t[None, :, None], (16, t.size, 22)))
    )
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-5)
    # Equal angular steps along the arc: the angle between consecutive frames is constant.
    step = np.asarray(rot.rotation_angle(rot.qmul(rot.qinv(q[:, :-1]), q[:, 1:])))
    np.testing.assert_allclose(step, np.broadcast_to(step[:, :1], step.shape), atol=2e-3)
    # Joint motion is continuous: no frame-to-frame jump larger than a few centimetres.
    assert np.abs(np.diff(m, axis=1)).max() < 0.1


def test_interpolate_poses_by_group(clip_joints):
    poses = np.concatenate([clip_joints["000000"][:5], clip_joints["012314"][:4]])
    motions, pairs = interp.interpolate_poses(poses, groups=np.array([0] * 5 + [1] * 4))
    assert motions.shape == (5, interp.NUM_FRAMES, 22, 3)
    np.testing.assert_array_equal(pairs, [[0, 3], [1, 4], [2, 0], [5, 7], [6, 8]])
    np.testing.assert_allclose(motions[:, 0], poses[pairs[:, 0]], atol=1e-5)


def test_stance_foot_is_held_to_the_speed_limit(clip_joints):
    """A real pose carried along x at 1 m/s (20 fps: 5 cm a frame) slides every foot joint at
    1 m/s; limited to 0.1 m/s, every joint then moves 0.5 cm a frame, y untouched; a motion
    already below the limit is returned as it is."""
    pose = np.asarray(clip_joints["012314"][0], np.float32)
    t = np.arange(10, dtype=np.float32)[:, None, None]
    moving = pose[None] + t * np.array([0.05, 0.0, 0.0], np.float32)
    held = np.asarray(interp.limit_stance_slide(moving, 0.1))
    steps = np.diff(held, axis=0)
    np.testing.assert_allclose(steps[..., 0], 0.005, atol=1e-6)
    np.testing.assert_allclose(steps[..., 1:], 0.0, atol=1e-6)
    np.testing.assert_array_equal(held[0], moving[0])
    slow = pose[None] + t * np.array([0.0, 0.0, 0.004], np.float32)  # 0.08 m/s
    np.testing.assert_allclose(interp.limit_stance_slide(slow, 0.1), slow, atol=1e-7)
    # the stance joint is the lowest foot joint: lift the others and only its step counts
    lifted = moving.copy()
    lifted[:, [7, 10, 8], 1] += 0.2  # only the right toe (11) stays low
    lifted[:, 11, 0] = lifted[0, 11, 0]  # ... and planted
    np.testing.assert_array_equal(interp.limit_stance_slide(lifted, 0.1), lifted)
