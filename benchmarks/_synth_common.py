"""Shared helpers of the benchmarks: data locations, the machine line and a small timing utility."""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def shared_data() -> Path:
    """$BMOCAP_SHARED_DATA, else ../shared/data beside the checkout."""
    env = os.environ.get("BMOCAP_SHARED_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


def prior_dir() -> Path:
    """$BMOCAP_POSE_PRIOR_DIR, else the shared pose_prior folder."""
    env = os.environ.get("BMOCAP_POSE_PRIOR_DIR")
    return Path(env) if env else shared_data() / "pose_prior"


def real_poses() -> np.ndarray:
    """The frames of the shared HumanML3D clips as (N, 22, 3) poses."""
    folder = shared_data() / "humanml3d_samples" / "new_joints"
    return np.concatenate([np.load(p).astype(np.float32) for p in sorted(folder.glob("*.npy"))])


def yaw_copies(poses: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """n poses: the given ones repeated, each copy turned about Y and shifted (same validity)."""
    rng = np.random.default_rng(seed)
    idx = np.arange(n) % len(poses)
    angle = rng.uniform(-np.pi, np.pi, n)
    c, s = np.cos(angle), np.sin(angle)
    rot = np.zeros((n, 3, 3), np.float32)
    rot[:, 0, 0], rot[:, 0, 2], rot[:, 1, 1], rot[:, 2, 0], rot[:, 2, 2] = c, s, 1.0, -s, c
    out = np.einsum("nij,nkj->nki", rot, poses[idx])
    out[..., [0, 2]] += rng.normal(0.0, 1.0, (n, 1, 2))
    return out.astype(np.float32)


def best_time(fn, repeats: int = 3) -> float:
    """Smallest wall time of `repeats` calls of fn() (fn must block until done)."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def table(rows: list[tuple], header: tuple) -> str:
    """A plain Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(x) for x in row) + " |" for row in rows]
    return "\n".join(lines)


def machine() -> str:
    """CPU model (from /proc/cpuinfo) and the cores this process may use."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {cores()} cores"


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1
