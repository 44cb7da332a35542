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


def built_once(tmp_path_factory, name: str, build) -> Path:
    """The folder `build(folder)` makes, built once per test run and shared by the pytest-xdist
    workers: the first to ask builds it under a file lock (into a temporary folder, then
    renamed), the others wait for it and reuse it."""
    import filelock

    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the run's folder, common to its workers
    folder = base / f"shared-{name}"
    with filelock.FileLock(str(folder) + ".lock"):
        if not folder.is_dir():
            partial = base / f"shared-{name}.partial"
            if partial.exists():
                import shutil

                shutil.rmtree(partial)
            partial.mkdir()
            build(partial)
            partial.rename(folder)
    return folder


def built_in_place(tmp_path_factory, name: str, build) -> Path:
    """Like built_once, for outputs that must not move once built (they record their own
    paths): built in the final folder under the lock, finished when its .done marker exists;
    an unfinished folder left by a crashed run is built again."""
    import filelock

    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent
    folder = base / f"shared-{name}"
    marker = base / f"shared-{name}.done"
    with filelock.FileLock(str(folder) + ".lock"):
        if not marker.is_file():
            if folder.exists():
                import shutil

                shutil.rmtree(folder)
            folder.mkdir()
            build(folder)
            marker.write_text("done\n")
    return folder


@pytest.fixture(scope="session")
def tiny_experiments(tmp_path_factory) -> Path:
    """Every experiments/*.py run at the `tiny` scale in one workdir (jobs shared), then
    reported; built once per run (tests/stages/test_experiment.py and the notebooks read it)."""
    from bmocap_jax.stages import experiment, experiment_report

    def build(folder: Path) -> None:
        scale = experiment.scale_config("tiny")
        for path in sorted((REPO / "experiments").glob("*.py")):
            experiment.run_experiment(path, folder, scale, progress=False)
        experiment_report.write_report(folder)

    return built_in_place(tmp_path_factory, "tiny_experiments", build)


@pytest.fixture(scope="session")
def captioned_data(tmp_path_factory) -> Path:
    """The tiny captioned dataset of tests/evaluation/captioned.py: 6 families; train 8 clips
    per family (48), test 6 per family (36 = one batch of 32). Built once per run."""
    from tests.evaluation.captioned import write_dataset

    return built_once(tmp_path_factory, "captioned",
                      lambda folder: write_dataset(folder, {"train": 8, "test": 6}))


@pytest.fixture(scope="session")
def trained_workdir(tmp_path_factory, captioned_data) -> Path:
    """An evaluator workdir trained on `captioned_data` with its TINY_CONFIG, seed 0 (built once
    per run: tests/evaluation and tests/stages share it)."""
    from bmocap_jax.stages.evaluator import train_evaluator
    from tests.evaluation.captioned import TINY_CONFIG

    return built_once(
        tmp_path_factory, "evaluator_run",
        lambda folder: train_evaluator(captioned_data, folder, TINY_CONFIG, seed=0,
                                       progress=False),
    )


@pytest.fixture
def key():
    """A fresh typed PRNG key per test."""
    return jax.random.key(0)
