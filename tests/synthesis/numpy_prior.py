"""An independent, deliberately plain NumPy port of the Akhter & Black validity check.

Written only for the tests (and the side-by-side benchmark): one pose at a time, float64, raw
tables straight from the .mat file, the loop over the 11 model cells written out the way the
facts document describes `isvalid` (bone = parent minus child, torso frames from the shoulder
and hip vectors, child frames chained through the previous cell's frame, floor binning, NaN
plane = invalid, NaN feet valid unless the plane is NaN). It shares no code with
`bmocap_jax.synthesis.prior`. `calibrate_pose` is an independent version of the knee
calibration on the 17 joints (Rodrigues' formula, the shin frame rebuilt here).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import scipy.io as sio

EDGES = [(0, 1), (1, 2), (2, 3), (3, 4), (1, 5), (5, 6), (6, 7), (1, 8),
         (0, 9), (9, 10), (10, 11), (11, 12), (0, 13), (13, 14), (14, 15), (15, 16)]
CHILD_BONES = [2, 3, 5, 6, 7, 9, 10, 11, 13, 14, 15]
PARENT_BONES = [1, 2, 4, 5, 1, 8, 9, 10, 12, 13, 14]
FIRST_LEVEL = {2, 5, 7, 9, 13}


class NumpyPrior:
    """The raw model: lists of per-cell arrays, as loaded."""

    def __init__(self, folder: str | Path):
        folder = Path(folder)
        m = sio.loadmat(folder / "jointAngleModel_v2.mat")
        s = sio.loadmat(folder / "staticPose.mat")
        self.chlds = [int(c) - 1 for c in m["chlds"].ravel()]
        self.prnts = [int(p) - 1 for p in m["prnts"].ravel()]
        assert self.chlds == CHILD_BONES and self.prnts == PARENT_BONES
        edges = m["edges"].astype(np.int64) - 1
        assert [tuple(e) for e in edges.tolist()] == EDGES
        self.jmp = float(m["jmp"][0, 0])
        self.angle_sprd = [np.asarray(m["angleSprd"][0, k]).astype(bool) for k in range(11)]
        self.sep_plane = [np.asarray(m["sepPlane"][0, k], np.float64) for k in range(11)]
        self.e2 = [np.asarray(m["E2"][0, k], np.float64) for k in range(11)]
        self.bounds = [np.asarray(m["bounds"][0, k], np.float64) for k in range(11)]
        self.a = np.asarray(s["a"], np.float64).ravel()
        self.di = np.asarray(s["di"], np.float64)  # (3, 16)


def gram_schmidt(cols: np.ndarray) -> np.ndarray:
    """Classical Gram-Schmidt on the columns of a 3x3 matrix."""
    out = np.zeros((3, 3))
    for i in range(3):
        v = cols[:, i].copy()
        for j in range(i):
            v = v - np.dot(out[:, j], cols[:, i]) * out[:, j]
        out[:, i] = v / np.linalg.norm(v)
    return out


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def bins_of(local: np.ndarray, jmp: float) -> tuple[float, float]:
    """0-based (theta bin, phi bin) with the floor formula; NaN stays NaN."""
    x, y, z = local
    theta = math.degrees(math.atan2(y, x))
    phi = math.degrees(math.atan2(z, math.sqrt(x * x + y * y)))
    if math.isnan(theta) or math.isnan(phi):
        return float("nan"), float("nan")
    return float(math.floor((theta + 180.0) / jmp)), float(math.floor((phi + 90.0) / jmp))


def is_valid(pose: np.ndarray, prior: NumpyPrior, bins_out: dict | None = None) -> np.ndarray:
    """pose (3, 17) in the prior's joint order -> (16,) bool flags; `bins_out` (if given) gets
    each tested bone's 0-based (theta bin, phi bin)."""
    pose = np.asarray(pose, np.float64)
    bones = np.stack([pose[:, p] - pose[:, c] for p, c in EDGES], axis=1)  # (3, 16)
    shoulder = bones[:, 4] - bones[:, 1]
    hip = bones[:, 12] - bones[:, 8]
    back = bones[:, 0]
    flags = np.ones(16, bool)
    bins: dict[int, tuple[float, float]] = {}
    frame = None
    for k in range(11):
        c, p = CHILD_BONES[k], PARENT_BONES[k]
        if c in FIRST_LEVEL:
            side = hip if c in (9, 13) else shoulder
            a1, a2 = unit(side), unit(back)
            frame = gram_schmidt(np.stack([a1, a2, unit(np.cross(a1, a2))], axis=1))
            local = unit(frame.T @ bones[:, c])
            tb, pb = bins_of(local, prior.jmp)
            bins[c] = (tb, pb)
            flags[c] = bool(prior.angle_sprd[k][int(tb), int(pb)])
            continue
        previous = frame
        u = unit(bones[:, p])
        x1 = previous @ prior.di[:, p]
        a = previous @ prior.a
        if np.linalg.norm(u - a) < 1e-4 or np.linalg.norm(u + a) < 1e-4:
            n = np.cross(u, x1)
        else:
            n = np.cross(a, u)
        n = unit(n)
        frame = gram_schmidt(np.stack([u, n, np.cross(u, n)], axis=1))
        local = unit(frame.T @ bones[:, c])
        bins[c] = bins_of(local, prior.jmp)
        tp, pp = bins[p]
        if math.isnan(tp):
            flags[c] = False
            continue
        plane = prior.sep_plane[k][int(tp), int(pp)]
        if np.isnan(plane).any():
            flags[c] = False
            continue
        plane = plane / np.linalg.norm(plane[:3])
        if np.dot(plane[:3], local) + plane[3] > 0:
            flags[c] = False
            continue
        e2 = prior.e2[k][int(tp), int(pp)]
        t = gram_schmidt(np.stack([plane[:3], e2, np.cross(plane[:3], e2)], axis=1))
        u1, u2 = np.dot(t[:, 1], local), np.dot(t[:, 2], local)
        lo1, hi1, lo2, hi2 = prior.bounds[k][int(tp), int(pp)]
        if u1 < lo1 or u1 > hi1 or u2 < lo2 or u2 > hi2:
            flags[c] = False
    if bins_out is not None:
        bins_out.update(bins)
    return flags


def is_valid_many(poses: np.ndarray, prior: NumpyPrior) -> np.ndarray:
    """(N, 3, 17) -> (N, 16), one pose at a time."""
    return np.stack([is_valid(p, prior) for p in poses])


def rotate(axis: np.ndarray, angle: float, v: np.ndarray) -> np.ndarray:
    """Rodrigues: v rotated by `angle` radians about the unit `axis` (right hand)."""
    return (v * math.cos(angle) + np.cross(axis, v) * math.sin(angle)
            + axis * np.dot(axis, v) * (1.0 - math.cos(angle)))


def calibrate_pose(pose: np.ndarray, prior: NumpyPrior, offsets) -> np.ndarray:
    """pose (3, 17) -> the same with each ankle and foot rotated about its knee by the offset
    (right, left; radians, right hand) about axis 2 of the shin's child frame."""
    pose = np.array(pose, np.float64)
    back = pose[:, 0] - pose[:, 1]
    across = (pose[:, 0] - pose[:, 13]) - (pose[:, 0] - pose[:, 9])  # hip bone 12 - bone 8
    a1 = unit(across)
    hip = gram_schmidt(np.stack([a1, unit(back), unit(np.cross(a1, unit(back)))], axis=1))
    for (h, k, ankle, foot), thigh, offset in zip(((9, 10, 11, 12), (13, 14, 15, 16)),
                                                  (9, 13), offsets):
        u = unit(pose[:, h] - pose[:, k])
        a = hip @ prior.a
        if np.linalg.norm(u - a) < 1e-4 or np.linalg.norm(u + a) < 1e-4:
            n = np.cross(u, hip @ prior.di[:, thigh])
        else:
            n = np.cross(a, u)
        n = unit(n)
        for j in (ankle, foot):
            pose[:, j] = pose[:, k] + rotate(n, float(offset), pose[:, j] - pose[:, k])
    return pose
