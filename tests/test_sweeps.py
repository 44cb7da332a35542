"""Every sweep file in experiments/sweeps/ defines a valid sweep, and its first member trains."""

from pathlib import Path

import pytest

from bmocap_jax.data import toy
from bmocap_jax.errors import ConfigError
from bmocap_jax.stages import sweep

EXPERIMENTS = sorted((Path(__file__).resolve().parents[1] / "experiments" / "sweeps").glob("*.py"))
TINY = [
    "model.width=16",
    "model.code_dim=8",
    "model.depth=1",
    "data.batch_size=4",
    "data.window=16",
    "run.steps=2",
    "run.log_every=1",
    "run.checkpoint_every=2",
]


@pytest.fixture(scope="module")
def toy_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    toy.write_toy_dataset(root, clips=14, seed=0, progress=False)
    return root


def test_there_are_experiments():
    assert {p.name for p in EXPERIMENTS} >= {"codebook_size_sweep.py", "mixing_ratio_sweep.py"}


@pytest.mark.parametrize("path", EXPERIMENTS, ids=[p.name for p in EXPERIMENTS])
def test_every_member_config_is_valid(path):
    module = sweep.load_experiment(path)
    base, members = module.get_config(), list(module.sweep())
    assert members, f"{path.name} defines no members"
    configs = [sweep.member_config(base, m) for m in members]
    names = {sweep.member_name(m) for m in members}
    assert len(names) == len(members), "two members share a work folder"
    # each override reached the config it names
    for member, cfg in zip(members, configs):
        for key, value in member.items():
            section, field = key.split(".")
            assert str(getattr(getattr(cfg, section), field)) == str(value)


@pytest.mark.parametrize("path", EXPERIMENTS, ids=[p.name for p in EXPERIMENTS])
def test_first_member_runs_at_tiny_size(path, toy_root, tmp_path):
    # the embedded data stands in for both sources (any HumanML3D-layout folder works as synthetic)
    rows = sweep.run_sweep(path, tmp_path / "run", toy_root, toy_root, eval_splits=["val"],
                           extra_overrides=TINY, only=[0], progress=False)
    assert len(rows) == 1 and rows[0]["mpjpe_global_mm[val]"] > 0


def test_a_bad_override_names_the_field():
    base = sweep.load_experiment(EXPERIMENTS[0]).get_config()
    with pytest.raises(ConfigError, match="num_codez"):
        sweep.member_config(base, {"model.num_codez": 4})
