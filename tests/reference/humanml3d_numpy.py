"""A straightforward per-clip numpy version of the HumanML3D codec, for parity tests and benchmarks.

Written independently of bmocap_jax: rotation matrices (Rodrigues) instead of quaternions, heading
angles instead of heading quaternions, and SciPy's own gaussian_filter1d. Reference mode only.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19]
CHAIN_STARTS = {2: 0, 1: 0, 3: 0, 14: 0, 13: 0}  # first joints of chains: frame is the root heading
REST = np.array(
    [[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, -1, 0], [0, 1, 0], [0, -1, 0],
     [0, -1, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1], [0, 1, 0], [1, 0, 0], [-1, 0, 0], [0, 0, 1],
     [0, -1, 0], [0, -1, 0], [0, -1, 0], [0, -1, 0], [0, -1, 0], [0, -1, 0]],
    dtype=np.float64,
)


def ry(theta: np.ndarray) -> np.ndarray:
    """Rotation matrices about +Y, (..., 3, 3)."""
    c, s = np.cos(theta), np.sin(theta)
    m = np.zeros(np.shape(theta) + (3, 3))
    m[..., 0, 0] = c
    m[..., 0, 2] = s
    m[..., 1, 1] = 1.0
    m[..., 2, 0] = -s
    m[..., 2, 2] = c
    return m


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimal-arc rotation matrix taking unit a onto unit b (Rodrigues), (..., 3, 3)."""
    v = np.cross(a, b)
    c = np.sum(a * b, -1)
    vx = np.zeros(v.shape[:-1] + (3, 3))
    vx[..., 0, 1], vx[..., 0, 2] = -v[..., 2], v[..., 1]
    vx[..., 1, 0], vx[..., 1, 2] = v[..., 2], -v[..., 0]
    vx[..., 2, 0], vx[..., 2, 1] = -v[..., 1], v[..., 0]
    factor = 1.0 / (1.0 + c)
    return np.eye(3) + vx + vx @ vx * factor[..., None, None]


def heading_angle(forward: np.ndarray) -> np.ndarray:
    """Angle theta such that ry(theta) turns the horizontal forward direction onto +Z."""
    return -np.arctan2(forward[..., 0], forward[..., 2])


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def encode(joints: np.ndarray, target_lengths: np.ndarray) -> np.ndarray:
    """(T, 22, 3) -> (T-1, 263), the released data's conventions."""
    p = np.asarray(joints, np.float64)
    n = p.shape[0]
    # uniform skeleton
    src = np.linalg.norm(p[0, 1:] - p[0, PARENTS[1:]], axis=-1)
    scale = (target_lengths[5] + target_lengths[8]) / (src[4] + src[7])
    dirs = unit(p[:, 1:] - p[:, PARENTS[1:]])
    q = np.zeros_like(p)
    q[:, 0] = p[:, 0] * scale
    for k in range(1, 22):
        q[:, k] = q[:, PARENTS[k]] + dirs[:, k - 1] * target_lengths[k]
    # floor, origin, facing
    q[..., 1] -= q[..., 1].min()
    q -= q[0, 0] * np.array([1, 0, 1])
    across = (q[0, 2] - q[0, 1]) + (q[0, 17] - q[0, 16])
    fwd = unit(np.cross([0.0, 1.0, 0.0], unit(across)))
    g = q @ ry(heading_angle(fwd)).T
    # contacts
    step = np.sum((g[1:, [7, 10, 8, 11]] - g[:-1, [7, 10, 8, 11]]) ** 2, -1)
    contacts = (step < 0.002).astype(np.float64)
    # per-frame heading (quirky across vector, smoothed forward)
    across_t = unit((g[:, 1] - g[:, 2]) + (g[:, 17] - g[:, 16]))
    fwd_t = np.cross(np.array([0.0, 1.0, 0.0])[None], across_t)
    fwd_t = unit(gaussian_filter1d(fwd_t, 20, axis=0, mode="nearest"))
    theta = heading_angle(fwd_t)
    theta[0] = 0.0
    heading = ry(theta)  # (T, 3, 3)
    yaw_rate = np.arcsin(np.sin((theta[1:] - theta[:-1]) / 2.0))
    root_step = np.einsum("tij,tj->ti", heading[1:], g[1:, 0] - g[:-1, 0])[:, [0, 2]]
    centred = g - g[:, :1] * np.array([1, 0, 1])
    ric = np.einsum("tij,tkj->tki", heading, centred)[:, 1:]
    # local rotation matrices: swing-only global bone rotations relative to the frame parent
    bones = unit(g[:, 1:] - g[:, PARENTS[1:]])
    glob = rotation_between(np.broadcast_to(REST[1:], bones.shape), bones)  # (T, 21, 3, 3)
    local = np.zeros_like(glob)
    for k in range(1, 22):
        frame = CHAIN_STARTS.get(k, PARENTS[k])
        parent = heading if frame == 0 else glob[:, frame - 1]
        local[:, k - 1] = np.swapaxes(parent, -1, -2) @ glob[:, k - 1]
    rot6d = np.concatenate([local[..., :, 0], local[..., :, 1]], axis=-1).reshape(n, -1)
    local_vel = np.einsum("tij,tkj->tki", heading[:-1], g[1:] - g[:-1]).reshape(n - 1, -1)
    return np.concatenate(
        [
            yaw_rate[:, None],
            root_step,
            g[:-1, 0, 1:2],
            ric[:-1].reshape(n - 1, -1),
            rot6d[:-1],
            local_vel,
            contacts,
        ],
        axis=-1,
    )


def decode(features: np.ndarray) -> np.ndarray:
    """(T, 263) -> (T, 22, 3) from the root and ric features."""
    f = np.asarray(features, np.float64)
    half = np.concatenate([[0.0], np.cumsum(f[:-1, 0])])
    inverse = ry(-2.0 * half)  # heading frame -> world
    step = np.zeros((f.shape[0], 3))
    step[1:, 0], step[1:, 2] = f[:-1, 1], f[:-1, 2]
    root = np.cumsum(np.einsum("tij,tj->ti", inverse, step), axis=0)
    root[:, 1] = f[:, 3]
    ric = f[:, 4:67].reshape(-1, 21, 3)
    body = np.einsum("tij,tkj->tki", inverse, ric) + (root * np.array([1, 0, 1]))[:, None]
    return np.concatenate([root[:, None], body], axis=1)
