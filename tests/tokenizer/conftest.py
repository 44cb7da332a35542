"""Fixtures of the tokenizer tests."""

import pytest

from bmocap_jax.data import toy


@pytest.fixture(scope="session")
def toy_root(tmp_path_factory):
    """A 14-clip embedded dataset (seed 0) with its splits, Mean/Std and captions."""
    root = tmp_path_factory.mktemp("toy")
    toy.write_toy_dataset(root, clips=14, seed=0, progress=False)
    return root
