"""Fixtures: the tiny evaluator config (the captioned dataset and the evaluator trained on it
are in tests/conftest.py, shared with tests/stages)."""

from __future__ import annotations

import pytest

from bmocap_jax.configs.evaluator import EvaluatorTrainConfig
from tests.evaluation.captioned import TINY_CONFIG


@pytest.fixture(scope="session")
def tiny_config() -> EvaluatorTrainConfig:
    return TINY_CONFIG
