"""Shared pytest fixtures.

Real data is read from ../shared/data beside the checkout (or $BMOCAP_SHARED_DATA). When the
shared folder itself is absent the tests that need it are skipped with a message saying what to
download; when the folder exists but a file is missing, they fail.
"""

from __future__ import annotations

import os
from pathlib import Path

# Tests compile many small programs: XLA's cheap-compile mode roughly halves the suite's time.
# Set before jax is imported; subprocesses and notebook kernels inherit it.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
# XLA:CPU's older loop emitters compile the suite's many small fusions about twice as fast as
# the MLIR fusion emitters (measured: the cold quick demo 110 s -> 60 s); numerics are checked
# against references with tolerances, and determinism within one setting, so either serves.
if "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false"
    ).strip()
# A compilation cache shared by the test workers (pytest -n 2), subprocesses and notebook kernels
# of one run: a program compiled by one is loaded by the others.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".jax_cache")
)
# Cache every program, not only those over a second to compile: the suite compiles thousands of
# small ones, and the other worker, subprocesses and notebook kernels load them instead.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import jax  # noqa: E402
import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

DOWNLOAD_HINT = (
    "Put the shared data beside the checkout as ../shared/data (or set BMOCAP_SHARED_DATA): "
    "humanml3d_samples/ (HumanML3D clips 000000 and 012314 with Mean.npy/Std.npy and splits, "
    "from EricGuo5513/HumanML3D and EricGuoICT/HumanML3D), pose_prior/ (Akhter & Black "
    "jointAngleModel_v2.mat, staticPose.mat, testPose.mat) and bvh_samples/ (CMU BVH clips)."
)


def shared_data_root() -> Path | None:
    env = os.environ.get("BMOCAP_SHARED_DATA")
    root = Path(env) if env else REPO.parent / "shared" / "data"
    return root if root.is_dir() else None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    root = shared_data_root()
    if root is None:
        pytest.skip("shared data folder not found. " + DOWNLOAD_HINT)
    return root


@pytest.fixture(scope="session")
def humanml3d_samples(shared_data: Path) -> Path:
    path = shared_data / "humanml3d_samples"
    assert path.is_dir(), f"{path} is missing. " + DOWNLOAD_HINT
    return path


@pytest.fixture(scope="session")
def pose_prior_dir(shared_data: Path) -> Path:
    path = shared_data / "pose_prior"
    assert (path / "jointAngleModel_v2.mat").is_file(), f"{path} is incomplete. " + DOWNLOAD_HINT
    return path


@pytest.fixture(scope="session")
def bvh_samples(shared_data: Path) -> Path:
    path = shared_data / "bvh_samples"
    assert path.is_dir(), f"{path} is missing. " + DOWNLOAD_HINT
    return path


@pytest.fixture
def key():
    """A fresh typed PRNG key per test."""
    return jax.random.key(0)
