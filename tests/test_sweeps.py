"""Every sweep file in experiments/sweeps/ defines a valid sweep (each member's overrides reach
the config it names). Running a sweep is tested in tests/tokenizer/test_sweep.py; the files are
configs only, so training one member of each would test the trainer again, not the file."""

from pathlib import Path

import pytest

from bmocap_jax.errors import ConfigError
from bmocap_jax.stages import sweep

EXPERIMENTS = sorted((Path(__file__).resolve().parents[1] / "experiments" / "sweeps").glob("*.py"))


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


def test_a_bad_override_names_the_field():
    base = sweep.load_experiment(EXPERIMENTS[0]).get_config()
    with pytest.raises(ConfigError, match="num_codez"):
        sweep.member_config(base, {"model.num_codez": 4})
