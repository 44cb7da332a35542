"""Fixtures: the tiny captioned dataset and a tiny evaluator trained on it (see captioned.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from bmocap_jax.configs.evaluator import EvaluatorTrainConfig
from tests.evaluation.captioned import TINY_CONFIG, write_dataset


@pytest.fixture(scope="session")
def tiny_config() -> EvaluatorTrainConfig:
    return TINY_CONFIG


@pytest.fixture(scope="session")
def captioned_data(tmp_path_factory) -> Path:
    """6 families; train 8 clips per family (48), test 6 per family (36 = one batch of 32)."""
    return write_dataset(tmp_path_factory.mktemp("captioned"), {"train": 8, "test": 6})


@pytest.fixture(scope="session")
def trained_workdir(tmp_path_factory, captioned_data) -> Path:
    from bmocap_jax.stages.evaluator import train_evaluator

    workdir = tmp_path_factory.mktemp("evaluator_run")
    train_evaluator(captioned_data, workdir, TINY_CONFIG, seed=0, progress=False)
    return workdir
