"""Shared helpers of the benchmarks: data locations, the machine line and small timing utilities."""

from __future__ import annotations

import contextlib
import functools
import os
import platform
import threading
import time
from collections.abc import Iterator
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


class StageTimer:
    """Wall time per stage of a library run, from its own functions wrapped in place.

    `patch(owner, attr, stage)` inside `with timer.active():` replaces `owner.attr` (a module
    global, so calls from inside that module go through it too) by a wrapper that times the
    call until its JAX outputs are ready (`jax.block_until_ready`); every wrapper is removed on
    exit. Times are exclusive: a timed call inside another one (on the same thread) is booked
    under "outer / inner" and subtracted from the outer stage. `seconds` lists the stages in
    the order they first ran; `background` holds those that ran off the main thread (they
    overlap the main thread's, so only the main thread's rows add up to the wall time).
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.background: set[str] = set()
        self._local = threading.local()  # .stack: [path, child seconds] of the running calls
        self._lock = threading.Lock()
        self._patches: list[tuple[object, str, object]] | None = None

    @contextlib.contextmanager
    def active(self) -> Iterator[StageTimer]:
        self._patches = []
        try:
            yield self
        finally:
            for owner, attr, original in reversed(self._patches):
                setattr(owner, attr, original)
            self._patches = None

    def patch(self, owner, attr: str, stage: str) -> None:
        import jax

        assert self._patches is not None, "patch inside `with timer.active():`"
        original = getattr(owner, attr)

        @functools.wraps(original)
        def timed(*args, **kwargs):
            stack = self._local.__dict__.setdefault("stack", [])
            path = f"{stack[-1][0]} / {stage}" if stack else stage
            if stack and stack[-1][0].rsplit(" / ", 1)[-1] == stage:
                path = stack[-1][0]  # a stage calling itself: one row
            with self._lock:
                self.seconds.setdefault(path, 0.0)
                if threading.current_thread() is not threading.main_thread():
                    self.background.add(path)
            stack.append([path, 0.0])
            t0 = time.perf_counter()
            try:
                return jax.block_until_ready(original(*args, **kwargs))
            finally:
                elapsed = time.perf_counter() - t0
                _, child = stack.pop()
                with self._lock:
                    self.seconds[path] += elapsed - child
                if stack:
                    stack[-1][1] += elapsed

        self._patches.append((owner, attr, original))
        setattr(owner, attr, timed)
