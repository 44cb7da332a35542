"""Fixtures of the synthesis tests: the loaded prior (jnp and the independent NumPy port) and
the frames of the two shared HumanML3D clips as poses."""

from __future__ import annotations

import numpy as np
import pytest

from bmocap_jax.stages import pose_prior as prior_data
from tests.synthesis import numpy_prior

CLIPS = ("000000", "012314")


@pytest.fixture(scope="session")
def prior(pose_prior_dir):
    return prior_data.load_pose_prior(pose_prior_dir)


@pytest.fixture(scope="session")
def np_prior(pose_prior_dir):
    return numpy_prior.NumpyPrior(pose_prior_dir)


@pytest.fixture(scope="session")
def clip_joints(humanml3d_samples) -> dict[str, np.ndarray]:
    return {
        c: np.load(humanml3d_samples / "new_joints" / f"{c}.npy").astype(np.float32) for c in CLIPS
    }


@pytest.fixture(scope="session")
def real_poses(clip_joints) -> tuple[np.ndarray, np.ndarray]:
    """(286, 22, 3) frames of both clips and their group ids (0 for 000000, 1 for 012314)."""
    poses = np.concatenate([clip_joints[c] for c in CLIPS])
    groups = np.repeat(np.arange(len(CLIPS)), [len(clip_joints[c]) for c in CLIPS])
    return poses, groups
