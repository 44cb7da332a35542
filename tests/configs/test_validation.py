"""Config values are checked where they are parsed (`--set`, config files, saved configs): a bad
value is a ConfigError naming the key, the value and what is allowed, before any work starts."""

from __future__ import annotations

import dataclasses
import importlib
import math

import pytest

from bmocap_jax.configs import base
from bmocap_jax.configs import evaluator as ec
from bmocap_jax.configs import generator as gc
from bmocap_jax.configs import synthesis as sc
from bmocap_jax.configs import tokenizer as tc
from bmocap_jax.configs import trajectory as jc
from bmocap_jax.errors import ConfigError

MODULES = {"tokenizer": tc, "trajectory": jc, "generator": gc, "evaluator": ec}


def _synth_config():
    from bmocap_jax.stages.synth import SynthConfig

    return SynthConfig()


def test_every_preset_and_default_is_allowed():
    for name, module in MODULES.items():
        for preset, cfg in module.PRESETS.items():
            assert base.problems(cfg) == [], (name, preset)
    assert base.problems(_synth_config()) == []


@pytest.mark.parametrize(
    ("module", "item", "expected"),
    [
        (tc, "model.width=-8", "--set model.width=-8: model.width must be an integer >= 1, got -8"),
        (tc, "model.depth=0", "model.depth must be an integer >= 1, got 0"),
        (tc, "quantizer.mu=1.5", "quantizer.mu must be a probability in [0, 1], got 1.5"),
        (tc, "optim.lr=nan", "optim.lr must be a finite number, got nan"),
        (tc, "optim.b2=1", "optim.b2 must be a number in [0, 1), got 1.0"),
        (tc, "model.activation=tanh", "model.activation must be one of 'relu', 'silu', 'gelu'"),
        (tc, "data.ratio=2", "data.ratio must be REAL:SYNTHETIC"),
        (tc, "optim.milestones=[10,-1]", "optim.milestones must be a list whose items are each"),
        (tc, "run.log_every=0", "run.log_every must be an integer >= 1, got 0"),
        (jc, "run.steps=0", "run.steps must be an integer >= 1, got 0"),
        (jc, "model.heads=3", "expected model.width to be a multiple of model.heads, got "
                              "model.width = 64, model.heads = 3"),
        (jc, "data.min_window=500", "expected data.min_window <= data.max_window"),
        (jc, "data.start_probability=-0.1", "data.start_probability must be a probability"),
        (jc, "model.dropped_inputs=ric,nose", "model.dropped_inputs must be a list whose items"),
        (jc, "model.dropout=1", "model.dropout must be a number in [0, 1), got 1.0"),
        (gc, "model.n_head=3", "expected model.embed_dim to be a multiple of model.n_head"),
        (gc, "data.pkeep=2", "data.pkeep must be a probability in [0, 1], or -1"),
        (gc, "optim.lr=inf", "optim.lr must be a finite number, got inf"),
        (gc, "init.token_rows=copy", "init.token_rows must be one of 'keep', 'reinit'"),
        (ec, "feat_bias=0", "feat_bias must be a number > 0, got 0.0"),
        (ec, "model.dim_text_hidden=0", "model.dim_text_hidden must be an integer >= 1, got 0"),
        (ec, "min_motion_len=300", "expected min_motion_len < max_motion_len"),
        (ec, "text=bert", "text must be one of 'glove', 'vocab', got 'bert'"),
    ],
)
def test_a_bad_set_value_names_the_key_the_value_and_what_is_allowed(module, item, expected):
    cfg = module.PRESETS["cpu_small"]
    with pytest.raises(ConfigError) as info:
        module.apply_overrides(cfg, [item])
    message = str(info.value)
    assert expected in message and message.startswith(f"--set {item}:")


def test_synthesis_settings_are_checked_by_key():
    cfg = _synth_config()
    for item, expected in [
        ("synthesis.frames=1", "--set synthesis.frames=1: synthesis.frames must be an integer "
                               ">= 2, got 1"),
        ("synthesis.multiplier=0", "synthesis.multiplier must be a number > 0, got 0.0"),
        ("synthesis.mode=fixed", "synthesis.mode must be one of 'reference', 'corrected'"),
        ("synthesis.min_source_poses=500", "expected synthesis.min_source_poses <= "
                                           "synthesis.max_source_poses"),
        ("shard_clips=0", "shard_clips must be an integer >= 1, got 0"),
        # EvolutionParams checks itself; the message gains the --set item
        ("evolution.generations=-1", "--set evolution.generations=-1: generations must be >= 0"),
    ]:
        with pytest.raises(ConfigError) as info:
            base.apply_overrides(cfg, [item])
        assert expected in str(info.value), item
    ok = base.apply_overrides(cfg, ["synthesis.frames=2", "evolution.generations=0"])
    assert ok.synthesis.frames == 2


def test_every_bad_value_is_reported_at_once_and_good_ones_pass():
    with pytest.raises(ConfigError) as info:
        tc.apply_overrides(tc.CPU_SMALL, ["model.width=-8", "run.steps=5", "data.batch_size=0"])
    message = str(info.value)
    assert "--set model.width=-8" in message and "--set data.batch_size=0" in message
    assert "run.steps" not in message
    # the edge values the tests and the demo use stay allowed
    cfg = tc.apply_overrides(tc.CPU_SMALL, ["optim.lr=0.0", "quantizer.mu=1.0",
                                            "optim.milestones=[]", "run.eval_every=0"])
    assert cfg.optim.lr == 0.0 and cfg.optim.milestones == ()
    assert gc.apply_overrides(gc.CPU_SMALL, ["data.pkeep=-1"]).data.pkeep == -1
    assert ec.apply_overrides(ec.CPU_SMALL, ["steps=0", "eval_every=0"]).steps == 0


def test_saved_configs_are_checked_too():
    saved = tc.to_dict(tc.CPU_SMALL)
    saved["model"]["width"] = "wide"
    with pytest.raises(ConfigError, match=r"tokenizer config: model.width must be an integer, "
                                          r"got 'wide'"):
        tc.config_from_dict(saved)
    saved = tc.to_dict(tc.CPU_SMALL)
    saved["quantizer"]["mu"] = 2
    with pytest.raises(ConfigError, match=r"quantizer.mu must be a probability in \[0, 1\], got 2"):
        tc.config_from_dict(saved)
    with pytest.raises(ConfigError, match="section 'run' expected a JSON object of RunConfig"):
        tc.config_from_dict({"run": [1, 2]})
    with pytest.raises(ConfigError, match=r"unknown fields \['heads'\] in section 'model'"):
        tc.config_from_dict({"model": {"heads": 4}})
    with pytest.raises(ConfigError, match=r"optim.milestones must be a list"):
        gc.config_from_dict({"optim": {"milestones": 5}})
    back = jc.config_from_dict(jc.to_dict(jc.CPU_SMALL))
    assert back == jc.CPU_SMALL


def test_config_files_are_checked(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text(
        "from bmocap_jax.configs import tokenizer as tc\n"
        "def get_config():\n"
        "    return tc.TokenizerConfig(model=tc.ModelConfig(width=0))\n"
    )
    with pytest.raises(ConfigError, match=r"bad.py: model.width must be an integer >= 1, got 0"):
        tc.get_config(str(bad))
    other = tmp_path / "other.py"
    other.write_text("from bmocap_jax.configs import generator as gc\n"
                     "def get_config():\n    return gc.CPU_SMALL\n")
    with pytest.raises(ConfigError, match=r"a GeneratorConfig, expected a TokenizerConfig"):
        tc.get_config(str(other))
    (tmp_path / "folder.py").mkdir()
    with pytest.raises(ConfigError, match="is a directory"):
        tc.get_config(str(tmp_path / "folder.py"))


def test_registered_rules_name_real_classes_and_fields():
    """Rules registered by name (for dataclasses above configs/) match the classes' fields."""
    for key, (rules, relations) in base._RULES.items():
        module, _, name = key.rpartition(".")
        cls = getattr(importlib.import_module(module), name)
        fields = {f.name for f in dataclasses.fields(cls)}
        used = set(rules) | {n for r in relations for n in r.fields}
        assert used <= fields, (key, used - fields)
    assert sc.SYNTHESIS_PARAMS in base._RULES and sc.SYNTH_CONFIG in base._RULES
    with pytest.raises(TypeError, match="no fields"):
        base.register_constraints(tc.RunConfig, nope=base.POSITIVE_INT)


def test_choices_match_the_code_that_uses_them():
    from bmocap_jax.features.humanml3d import MODES
    from bmocap_jax.synthesis.trajectory import BODY_GROUPS
    from bmocap_jax.tokenizer.encdec import ACTIVATIONS
    from bmocap_jax.tokenizer.losses import RECONSTRUCTION

    assert set(tc.ACTIVATIONS) == set(ACTIVATIONS)
    assert set(tc.RECONSTRUCTIONS) == set(RECONSTRUCTION)
    assert tuple(jc.BODY_GROUPS) == tuple(BODY_GROUPS)
    assert tuple(sc.FEATURE_MODES) == tuple(MODES)
    from bmocap_jax.synthesis.pipeline import HEIGHTS

    assert tuple(sc.HEIGHTS) == tuple(HEIGHTS)


def test_the_kind_of_a_saved_config():
    for name, module in MODULES.items():
        top = next(cls for k, cls in base.kinds().items() if k == name)
        cfg = module.PRESETS["cpu_small"]
        assert isinstance(cfg, top)
        assert base.detect_kind(base.to_dict(cfg)) == name
        assert base.kind_of_config(cfg) == name
    # run.json and a generator checkpoint wrap the stage's config under its name
    assert base.detect_kind({"tokenizer": {}, "real": "x"}) == "tokenizer"
    assert base.detect_kind({"generator": {}, "tokenizer_hash": "h"}) == "generator"
    assert base.detect_kind({"model": {}}) is None  # could be several
    assert base.detect_kind({"nope": 1}) is None
    with pytest.raises(ConfigError, match="this is an evaluator run, not a tokenizer run"):
        base.check_same_model(base.to_dict(ec.CPU_SMALL), tc.CPU_SMALL, "W")


def test_finite_check_covers_every_float_field():
    cfg = dataclasses.replace(jc.CPU_SMALL, loss=dataclasses.replace(jc.CPU_SMALL.loss,
                                                                     beta=math.inf))
    (problem,) = base.problems(cfg)
    assert problem.keys == ("loss.beta",) and "finite" in problem.message
