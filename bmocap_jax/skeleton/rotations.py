"""The one rotation module of bmocap_jax: quaternions, matrices, 6D, axis-angle, Euler, SLERP.

Conventions (those of the HumanML3D reference code):
  * quaternions are (w, x, y, z), scalar first, Hamilton product (i * j = k);
  * `qrot(q, v)` is the active rotation q v q*;
  * rotation matrices act on column vectors, `R @ v`;
  * 6D ("cont6d") is the first two matrix *columns*, column 0 then column 1.

Every function is pure jnp, works on arbitrary leading batch axes and is jit/vmap friendly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array

_EPS = 1e-8


def _cross(a: Array, b: Array) -> Array:
    """Cross product on the last axis (written out: jnp.cross broadcasts poorly under vmap)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def cross(a: Array, b: Array) -> Array:
    """Cross product of 3-vectors on the last axis."""
    return _cross(a, b)


def normalize(v: Array, axis: int = -1, eps: float = 0.0) -> Array:
    """v / |v| along `axis` (no epsilon by default, as the reference code)."""
    return v / (jnp.linalg.norm(v, axis=axis, keepdims=True) + eps)


def identity_quat(shape: tuple[int, ...] = (), dtype=jnp.float32) -> Array:
    """Identity quaternions of the given batch shape."""
    return jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0], dtype), (*shape, 4))


def qmul(q: Array, r: Array) -> Array:
    """Hamilton product q * r (broadcasting over leading axes)."""
    q, r = jnp.broadcast_arrays(q, r)
    w1, x1, y1, z1 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    w2, x2, y2, z2 = r[..., 0], r[..., 1], r[..., 2], r[..., 3]
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def qinv(q: Array) -> Array:
    """Conjugate; the inverse of a unit quaternion."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def qrot(q: Array, v: Array) -> Array:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4): q v q*."""
    q, v = jnp.broadcast_arrays(q, jnp.concatenate([jnp.zeros_like(v[..., :1]), v], -1))
    v = v[..., 1:]
    qvec = q[..., 1:]
    uv = _cross(qvec, v)
    uuv = _cross(qvec, uv)
    return v + 2.0 * (q[..., :1] * uv + uuv)


def qbetween(a: Array, b: Array) -> Array:
    """Minimal-arc unit quaternion taking direction a onto direction b.

    Scalar part |a||b| + a.b, vector part a x b, normalised (the reference formula). When a and b
    are opposite that formula is 0/0; we then return the half turn about an axis orthogonal to a.
    """
    a, b = jnp.broadcast_arrays(a, b)
    v = _cross(a, b)
    w = jnp.sqrt(jnp.sum(a * a, -1, keepdims=True) * jnp.sum(b * b, -1, keepdims=True))
    w = w + jnp.sum(a * b, -1, keepdims=True)
    q = jnp.concatenate([w, v], axis=-1)
    norm = jnp.linalg.norm(q, axis=-1, keepdims=True)
    # Antiparallel fallback: rotate by pi about any axis orthogonal to a.
    helper = jnp.where(
        jnp.abs(a[..., :1]) < 0.9,
        jnp.array([1.0, 0.0, 0.0], a.dtype),
        jnp.array([0.0, 1.0, 0.0], a.dtype),
    )
    axis = normalize(_cross(a, helper), eps=_EPS)
    half_turn = jnp.concatenate([jnp.zeros_like(w), axis], axis=-1)
    degenerate = norm < 1e-7 * jnp.maximum(jnp.linalg.norm(a, axis=-1, keepdims=True), _EPS)
    return jnp.where(degenerate, half_turn, q / jnp.where(degenerate, 1.0, norm))


def qfix(q: Array, axis: int = 0) -> Array:
    """Flip signs along `axis` (time) so that consecutive quaternions have a non-negative dot."""
    q = jnp.moveaxis(q, axis, 0)
    dots = jnp.sum(q[1:] * q[:-1], axis=-1)
    flips = jnp.cumsum((dots < 0).astype(jnp.int32), axis=0) % 2
    sign = jnp.concatenate([jnp.ones_like(flips[:1]), 1 - 2 * flips], axis=0)
    return jnp.moveaxis(q * sign[..., None].astype(q.dtype), 0, axis)


def quat_to_matrix(q: Array) -> Array:
    """(..., 4) -> (..., 3, 3); the standard scalar-first formula (q need not be unit)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    two_s = 2.0 / jnp.sum(q * q, axis=-1)
    m = jnp.stack(
        [
            1 - two_s * (y * y + z * z),
            two_s * (x * y - z * w),
            two_s * (x * z + y * w),
            two_s * (x * y + z * w),
            1 - two_s * (x * x + z * z),
            two_s * (y * z - x * w),
            two_s * (x * z - y * w),
            two_s * (y * z + x * w),
            1 - two_s * (x * x + y * y),
        ],
        axis=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(m: Array) -> Array:
    """(..., 3, 3) -> (..., 4) unit quaternion with w >= 0 (Shepperd's method, branch-free)."""
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    # Four candidate solutions; pick the numerically largest pivot.
    cand = jnp.stack(
        [
            jnp.stack(
                [
                    1 + trace,
                    m[..., 2, 1] - m[..., 1, 2],
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 1, 0] - m[..., 0, 1],
                ],
                -1,
            ),
            jnp.stack(
                [
                    m[..., 2, 1] - m[..., 1, 2],
                    1 + m00 - m11 - m22,
                    m[..., 0, 1] + m[..., 1, 0],
                    m[..., 0, 2] + m[..., 2, 0],
                ],
                -1,
            ),
            jnp.stack(
                [
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 0, 1] + m[..., 1, 0],
                    1 - m00 + m11 - m22,
                    m[..., 1, 2] + m[..., 2, 1],
                ],
                -1,
            ),
            jnp.stack(
                [
                    m[..., 1, 0] - m[..., 0, 1],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 1, 2] + m[..., 2, 1],
                    1 - m00 - m11 + m22,
                ],
                -1,
            ),
        ],
        axis=-2,
    )
    pivots = jnp.stack([trace, m00, m11, m22], axis=-1)
    best = jnp.argmax(pivots, axis=-1)
    q = jnp.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = normalize(q)
    return q * jnp.where(q[..., :1] < 0, -1.0, 1.0).astype(q.dtype)


def quat_to_cont6d(q: Array) -> Array:
    """(..., 4) -> (..., 6): matrix column 0 then column 1 (`quat_to_matrix`'s entries, the same
    expressions, without building the third column: 2.6x faster)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    two_s = 2.0 / jnp.sum(q * q, axis=-1)
    return jnp.stack(
        [
            1 - two_s * (y * y + z * z),
            two_s * (x * y + z * w),
            two_s * (x * z - y * w),
            two_s * (x * y - z * w),
            1 - two_s * (x * x + z * z),
            two_s * (y * z + x * w),
        ],
        axis=-1,
    )


def cont6d_to_matrix(d6: Array) -> Array:
    """(..., 6) -> (..., 3, 3): x = normalise(a); z = normalise(x cross b); y = z cross x."""
    x = normalize(d6[..., 0:3])
    z = normalize(_cross(x, d6[..., 3:6]))
    y = _cross(z, x)
    return jnp.stack([x, y, z], axis=-1)


def axis_angle_to_quat(aa: Array) -> Array:
    """Rotation vectors (..., 3) (axis times angle in radians) -> unit quaternions."""
    sq = jnp.sum(aa * aa, axis=-1, keepdims=True)
    # Taylor branch near zero, written so that gradients stay finite there too.
    small = sq < 1e-12
    angle = jnp.sqrt(jnp.where(small, 1.0, sq))
    w = jnp.where(small, 1.0 - sq / 8.0, jnp.cos(0.5 * angle))
    k = jnp.where(small, 0.5 - sq / 48.0, jnp.sin(0.5 * angle) / angle)
    return jnp.concatenate([w, aa * k], axis=-1)


def quat_to_axis_angle(q: Array) -> Array:
    """Unit quaternions -> rotation vectors with angle in [0, pi]."""
    q = q * jnp.where(q[..., :1] < 0, -1.0, 1.0).astype(q.dtype)
    s = jnp.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * jnp.arctan2(s, q[..., :1])
    small = s < 1e-7
    k = jnp.where(small, 2.0, angle / jnp.where(small, 1.0, s))
    return q[..., 1:] * k


def quat_about_axis(axis: Array, angle: Array) -> Array:
    """Quaternion for rotation by `angle` (radians) about unit `axis` (broadcasting)."""
    half = 0.5 * jnp.asarray(angle)[..., None]
    axis = jnp.asarray(axis, half.dtype)
    shape = jnp.broadcast_shapes(half.shape[:-1], axis.shape[:-1])
    half = jnp.broadcast_to(half, shape + (1,))
    axis = jnp.broadcast_to(axis, shape + (3,))
    return jnp.concatenate([jnp.cos(half), jnp.sin(half) * axis], axis=-1)


def yaw_quat(half_angle: Array) -> Array:
    """(cos a, 0, sin a, 0): the rotation by 2a about +Y, as HumanML3D builds root headings."""
    a = jnp.asarray(half_angle)
    z = jnp.zeros_like(a)
    return jnp.stack([jnp.cos(a), z, jnp.sin(a), z], axis=-1)


_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def euler_to_quat(angles: Array, order: str) -> Array:
    """Intrinsic Euler angles (radians, one column per letter of `order`) -> quaternion.

    `order="ZXY"` means q = q_Z(a0) * q_X(a1) * q_Y(a2), the BVH channel convention: the
    rotation listed first is outermost. Case is ignored.
    """
    order = order.lower()
    if sorted(order) != ["x", "y", "z"]:
        raise ValueError(f"Euler order must be a permutation of 'xyz', got {order!r}")
    q = None
    for i, letter in enumerate(order):
        axis = jnp.array(_AXES[letter], angles.dtype)
        qi = quat_about_axis(axis, angles[..., i])
        q = qi if q is None else qmul(q, qi)
    return q


def matrix_to_euler(m: Array, order: str) -> Array:
    """Inverse of `euler_to_quat` (through matrices): R = R_a(a0) R_b(a1) R_c(a2).

    Returns angles in radians; the middle angle lies in [-pi/2, pi/2].
    """
    order = order.lower()
    idx = {"x": 0, "y": 1, "z": 2}
    i, j, k = (idx[c] for c in order)
    # Parity of the permutation decides the signs (Shoemake's scheme for Tait-Bryan angles).
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    mid = jnp.arcsin(jnp.clip(sign * m[..., i, k], -1.0, 1.0))
    first = jnp.arctan2(-sign * m[..., j, k], m[..., k, k])
    last = jnp.arctan2(-sign * m[..., i, j], m[..., i, i])
    # Gimbal lock: fold everything into the first angle.
    locked = jnp.abs(sign * m[..., i, k]) > 1.0 - 1e-6
    first_locked = jnp.arctan2(sign * m[..., k, j], m[..., j, j])
    first = jnp.where(locked, first_locked, first)
    last = jnp.where(locked, 0.0, last)
    return jnp.stack([first, mid, last], axis=-1)


def quat_to_euler(q: Array, order: str) -> Array:
    """Unit quaternion -> intrinsic Euler angles in `order` (radians)."""
    return matrix_to_euler(quat_to_matrix(q), order)


def slerp(q0: Array, q1: Array, t: Array) -> Array:
    """Spherical linear interpolation along the shorter arc; t broadcasts against q[..., 0]."""
    t = jnp.asarray(t, q0.dtype)[..., None]
    shape = jnp.broadcast_shapes(q0.shape, q1.shape, t.shape[:-1] + (4,))
    q0, q1, t = (
        jnp.broadcast_to(q0, shape),
        jnp.broadcast_to(q1, shape),
        jnp.broadcast_to(t, shape[:-1] + (1,)),
    )
    dot = jnp.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = jnp.where(dot < 0, -q1, q1)
    dot = jnp.abs(dot)
    close = dot > 0.9995
    theta = jnp.arccos(jnp.clip(dot, -1.0, 1.0))
    sin_theta = jnp.sin(theta)
    safe = jnp.where(close, 1.0, sin_theta)
    w0 = jnp.where(close, 1.0 - t, jnp.sin((1.0 - t) * theta) / safe)
    w1 = jnp.where(close, t, jnp.sin(t * theta) / safe)
    return normalize(w0 * q0 + w1 * q1)


def rotation_angle(q: Array) -> Array:
    """Angle (radians, in [0, pi]) of unit quaternions."""
    return 2.0 * jnp.arctan2(jnp.linalg.norm(q[..., 1:], axis=-1), jnp.abs(q[..., 0]))
