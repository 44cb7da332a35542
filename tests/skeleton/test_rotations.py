"""Rotation conventions: round trips, closed forms, and SciPy as an independent reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bmocap_jax.skeleton import rotations as rot

RNG = np.random.default_rng(0)


def random_quats(n=64):
    q = RNG.normal(size=(n, 4)).astype(np.float32)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q * np.sign(q[:, :1])


def test_hamilton_product_units():
    i, j, k = (jnp.array(v, jnp.float32) for v in ([0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]))
    np.testing.assert_allclose(rot.qmul(i, j), k)
    np.testing.assert_allclose(rot.qmul(j, i), -k)


def test_qrot_matches_scipy_and_matrix():
    q = random_quats()
    v = RNG.normal(size=(64, 3)).astype(np.float32)
    expected = Rotation.from_quat(q[:, [1, 2, 3, 0]]).apply(v)  # scipy is scalar-last
    np.testing.assert_allclose(rot.qrot(q, v), expected, atol=2e-6)
    np.testing.assert_allclose(
        np.einsum("nij,nj->ni", rot.quat_to_matrix(q), v), expected, atol=2e-6
    )


def test_qrot_known_value():
    """Rotating +Z by 0.5 rad about +Y gives (sin 0.5, 0, cos 0.5)."""
    q = rot.quat_about_axis(jnp.array([0.0, 1.0, 0.0]), 0.5)
    np.testing.assert_allclose(
        rot.qrot(q, jnp.array([0.0, 0.0, 1.0])), [np.sin(0.5), 0, np.cos(0.5)], atol=1e-7
    )


def test_matrix_quat_round_trip_all_branches():
    q = random_quats(256)
    # include near-180-degree rotations that exercise every Shepperd pivot
    q[:3] = [[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [1e-4, 0.0, 0.0, 1.0]]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    back = np.asarray(rot.matrix_to_quat(rot.quat_to_matrix(q)))
    same = np.minimum(np.abs(back - q).max(-1), np.abs(back + q).max(-1))
    assert same.max() < 2e-6


def test_cont6d_is_the_first_two_matrix_columns_bit_for_bit():
    q = np.random.default_rng(3).normal(size=(500, 4)).astype(np.float32)  # not unit
    m = np.asarray(rot.quat_to_matrix(q))
    np.testing.assert_array_equal(
        rot.quat_to_cont6d(q), np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1))


def test_cont6d_round_trip_and_gram_schmidt():
    q = random_quats()
    m = np.asarray(rot.quat_to_matrix(q))
    d6 = np.asarray(rot.quat_to_cont6d(q))
    np.testing.assert_allclose(d6[:, :3], m[:, :, 0], atol=1e-7)  # column 0 first
    np.testing.assert_allclose(d6[:, 3:], m[:, :, 1], atol=1e-7)
    np.testing.assert_allclose(rot.cont6d_to_matrix(d6), m, atol=2e-6)
    noisy = d6 * 1.7 + 0.01 * RNG.normal(size=d6.shape)
    mat = np.asarray(rot.cont6d_to_matrix(noisy))
    np.testing.assert_allclose(
        mat @ np.swapaxes(mat, -1, -2), np.broadcast_to(np.eye(3), mat.shape), atol=2e-6
    )
    np.testing.assert_allclose(np.linalg.det(mat), 1.0, atol=2e-6)


def test_axis_angle_round_trip_and_scipy():
    aa = RNG.normal(size=(64, 3)).astype(np.float32)
    aa *= (np.pi * 0.95 / np.linalg.norm(aa, axis=-1).max())
    q = np.asarray(rot.axis_angle_to_quat(aa))
    np.testing.assert_allclose(Rotation.from_rotvec(aa).as_quat()[:, [3, 0, 1, 2]], q, atol=2e-6)
    np.testing.assert_allclose(rot.quat_to_axis_angle(q), aa, atol=3e-6)
    np.testing.assert_allclose(rot.axis_angle_to_quat(jnp.zeros(3)), [1, 0, 0, 0])
    g = jax.grad(lambda v: rot.axis_angle_to_quat(v).sum())(jnp.zeros(3))
    assert np.isfinite(np.asarray(g)).all()


def test_qbetween_maps_a_to_b_including_opposite():
    a = RNG.normal(size=(64, 3)).astype(np.float32)
    b = RNG.normal(size=(64, 3)).astype(np.float32)
    b[:4] = -a[:4] * 2.0  # antiparallel
    b[4] = a[4]
    q = rot.qbetween(a, b)
    unit_b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    unit_a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    np.testing.assert_allclose(rot.qrot(q, unit_a), unit_b, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-6)
    # minimal arc: the rotation angle equals the angle between a and b
    angle = np.arccos(np.clip(np.sum(unit_a * unit_b, -1), -1, 1))
    np.testing.assert_allclose(rot.rotation_angle(q), angle, atol=2e-3)


@pytest.mark.parametrize("order", ["xyz", "xzy", "yxz", "yzx", "zxy", "zyx"])
def test_euler_matches_scipy_intrinsic(order):
    angles = RNG.uniform(-1.2, 1.2, size=(32, 3)).astype(np.float32)
    q = np.asarray(rot.euler_to_quat(angles, order.upper()))
    expected = Rotation.from_euler(order.upper(), angles).as_quat()[:, [3, 0, 1, 2]]
    same = np.minimum(np.abs(q - expected).max(-1), np.abs(q + expected).max(-1))
    assert same.max() < 2e-6
    back = np.asarray(rot.quat_to_euler(q, order))
    np.testing.assert_allclose(back, angles, atol=2e-5)


def test_euler_gimbal_lock_reconstructs_rotation():
    angles = np.array([[0.3, np.pi / 2, 0.2]], np.float32)
    q = rot.euler_to_quat(angles, "xyz")
    back = rot.euler_to_quat(rot.quat_to_euler(q, "xyz"), "xyz")
    np.testing.assert_allclose(rot.quat_to_matrix(back), rot.quat_to_matrix(q), atol=2e-3)


def test_slerp_endpoints_norm_and_constant_speed():
    q0, q1 = random_quats(2)
    t = jnp.linspace(0, 1, 11)
    path = np.asarray(rot.slerp(q0[None], q1[None], t))
    np.testing.assert_allclose(path[0], q0, atol=1e-6)
    sign = 1.0 if np.dot(q0, q1) >= 0 else -1.0
    np.testing.assert_allclose(path[-1], sign * q1, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(path, axis=-1), 1.0, atol=1e-6)
    steps = np.asarray(rot.rotation_angle(rot.qmul(path[1:], rot.qinv(path[:-1]))))
    np.testing.assert_allclose(steps, steps.mean(), atol=1e-4)  # uniform angular speed
    # the shorter arc: the total angle is at most pi
    assert steps.sum() <= np.pi + 1e-4


def test_qfix_removes_sign_flips():
    q = random_quats(10)
    smooth = np.asarray(rot.slerp(q[0], q[1], jnp.linspace(0, 1, 20)))
    flipped = smooth * np.where(np.arange(20) % 3 == 0, -1.0, 1.0)[:, None]
    fixed = np.asarray(rot.qfix(flipped))
    assert (np.sum(fixed[1:] * fixed[:-1], -1) > 0).all()
    np.testing.assert_allclose(np.abs(fixed), np.abs(flipped))


def test_yaw_quat_is_double_angle_about_y():
    q = rot.yaw_quat(jnp.array(0.3))
    np.testing.assert_allclose(rot.rotation_angle(q), 0.6, atol=1e-6)
    np.testing.assert_allclose(q[jnp.array([1, 3])], [0, 0])
