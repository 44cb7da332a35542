"""The evaluator stage: training (two stages on the shared step loop, exact resume), evaluating
motions with a trained evaluator, and the `bmocap evaluator` / `bmocap eval` commands."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from bmocap_jax.cli.main import main
from bmocap_jax.configs import evaluator as configs
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.evaluation import metrics, training
from bmocap_jax.infra.logging import read_jsonl
from bmocap_jax.interop.t2m_evaluator import load_evaluator
from bmocap_jax.stages import evaluator as stage
from tests.evaluation.captioned import TINY_CONFIG, write_dataset


def _short(**changes):
    fields = dict(movement_steps=3, steps=4, save_every=100, eval_every=100, log_every=1)
    return dataclasses.replace(TINY_CONFIG, **{**fields, **changes})


# --------------------------------------------------------------------------------------------
# Training


def test_trained_evaluator_separates_held_out_pairs(trained_workdir, captioned_data):
    evaluator = load_evaluator(trained_workdir)
    test = layout.load_split(captioned_data, "test", captions=True).clips
    motions = evaluator.embed_motions_raw([c.features for c in test])
    texts = evaluator.embed_texts([c.captions[0] for c in test])
    rp = metrics.r_precision(texts, motions, 32, 3, key=jax.random.key(0))
    # 6 families in a batch of 32: perfect family recognition gives about 0.19 / 0.56;
    # chance 1/32, 3/32.
    assert rp[0] > 3 / 32 and rp[2] > 0.3, rp
    matched = np.linalg.norm(texts - motions, axis=1).mean()
    mismatched = np.linalg.norm(texts - np.roll(motions, 1, axis=0), axis=1).mean()
    assert matched < 0.6 * mismatched
    meta = json.loads((trained_workdir / "evaluator" / "evaluator.json").read_text())
    assert meta["text"]["kind"] == "vocab" and meta["normalizer"] is True
    assert meta["provenance"]["stats"] == "computed from the training split"
    assert meta["provenance"]["steps"] == TINY_CONFIG.movement_steps + TINY_CONFIG.steps
    # Root and foot-contact std are divided by feat_bias = 5 relative to the other dims' groups.
    assert evaluator.std[0] < evaluator.std[4]


def test_log_has_both_stages_and_validation(trained_workdir):
    log = read_jsonl(trained_workdir / "log.jsonl")
    movement = [r["step"] for r in log if r.get("stage") == "movement"]
    match = [r for r in log if r.get("stage") == "match"]
    val = [r for r in log if r.get("stage") == "val"]
    assert movement == [20]  # log_every 20 within the 30 movement steps
    assert [r["step"] for r in match] == list(range(40, 250, 20)) + [250]
    assert match[-1]["loss"] < match[0]["loss"]
    assert [r["step"] for r in val] == [110, 220, 250]  # every eval_every, and at the end
    assert all("val_top1" in r and "loss" not in r for r in val)
    provenance = json.loads((trained_workdir / "evaluator" / "evaluator.json").read_text())[
        "provenance"
    ]
    assert provenance["validation"] == {
        k: v for k, v in val[-1].items() if k not in ("stage", "step")
    }


def test_resume_gives_the_same_weights(tmp_path, captioned_data):
    cfg = _short()
    straight = stage.train_evaluator(captioned_data, tmp_path / "a", cfg, seed=1, progress=False)
    # Stopped in the co-embedding stage, then resumed.
    stage.train_evaluator(
        captioned_data, tmp_path / "b", dataclasses.replace(cfg, steps=1), seed=1, progress=False
    )
    resumed = stage.train_evaluator(captioned_data, tmp_path / "b", cfg, seed=1, progress=False)
    assert '"event": "resume", "step": 4' in (tmp_path / "b" / "log.jsonl").read_text()
    # Stopped at the end of the movement stage, then resumed.
    stage.train_evaluator(
        captioned_data, tmp_path / "c", dataclasses.replace(cfg, steps=0), seed=1, progress=False
    )
    boundary = stage.train_evaluator(captioned_data, tmp_path / "c", cfg, seed=1, progress=False)
    assert '"event": "resume", "step": 3' in (tmp_path / "c" / "log.jsonl").read_text()
    for other in (resumed, boundary):
        jax.tree.map(
            lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)),
            straight.params,
            other.params,
        )
        np.testing.assert_array_equal(straight.word_vectors, other.word_vectors)
        assert other.fingerprint == straight.fingerprint
    assert load_evaluator(tmp_path / "b").fingerprint == straight.fingerprint
    with pytest.raises(ConfigError, match="movement_steps"):
        stage.train_evaluator(
            captioned_data,
            tmp_path / "b",
            dataclasses.replace(cfg, movement_steps=5),
            seed=1,
            progress=False,
        )
    other_seed = stage.train_evaluator(captioned_data, tmp_path / "d", cfg, seed=2, progress=False)
    assert other_seed.fingerprint != straight.fingerprint


def test_compiled_steps_are_cached_on_the_settings():
    settings = training.StepSettings.from_config(TINY_CONFIG)
    same = training.StepSettings.from_config(dataclasses.replace(TINY_CONFIG, steps=7, log_every=3))
    assert stage._match_steps(settings) is stage._match_steps(same)
    assert stage._movement_step(settings, 0) is stage._movement_step(same, 0)
    assert stage._movement_step(settings, 0) is not stage._movement_step(settings, 1)
    changed = training.StepSettings.from_config(dataclasses.replace(TINY_CONFIG, lr=0.5))
    assert stage._match_steps(changed) is not stage._match_steps(settings)


def test_divergence_and_data_errors(tmp_path, captioned_data):
    with pytest.raises(DataError, match="evaluator training diverged at step"):
        stage.train_evaluator(
            captioned_data, tmp_path / "nan", _short(movement_lr=1e30, steps=0), progress=False
        )
    with pytest.raises(DataError, match="training needs at least batch_size = 64"):
        stage.train_evaluator(
            captioned_data, tmp_path / "big", _short(batch_size=64), progress=False
        )
    with pytest.raises(ConfigError, match="glove_dir"):
        stage.train_evaluator(
            captioned_data, tmp_path / "glove", _short(text="glove"), progress=False
        )


# --------------------------------------------------------------------------------------------
# Evaluating motions


def _write_predictions(data: Path, pred: Path) -> None:
    for cid in layout.read_split(data, "test"):
        x = layout.load_features(data, cid)
        layout.write_clip(
            pred, cid, features=x[:-3] * 0.9
        )  # shorter and scaled: a "reconstruction"


def test_evaluate_motions_is_deterministic(trained_workdir, captioned_data, tmp_path):
    pred = tmp_path / "pred"
    _write_predictions(captioned_data, pred)
    runs = []
    for k in range(2):
        results, table = stage.evaluate_motions(
            trained_workdir,
            captioned_data,
            pred,
            repeats=2,
            seed=3,
            out=tmp_path / f"r{k}.json",
            progress=False,
        )
        assert json.loads((tmp_path / f"r{k}.json").read_text()) == json.loads(json.dumps(results))
        assert (tmp_path / f"r{k}.md").read_text() == table
        runs.append(results)
    assert runs[0] == runs[1]
    p = runs[0]["protocol"]
    assert p["split"] == "test" and p["repeats"] == 2 and p["items"] == 36
    assert p["evaluator_fingerprint"] == load_evaluator(trained_workdir).fingerprint
    assert p["evaluator_source"] == "bmocap evaluator train"
    assert min(runs[0]["pred"]["fid"]["values"]) > 0.0
    gt_only, table = stage.evaluate_motions(
        trained_workdir, captioned_data, repeats=1, progress=False
    )
    assert not gt_only["pred"] and table.startswith("| Metric | Ground truth |\n")
    small = write_dataset(tmp_path / "small", {"test": 1})  # 6 clips: fewer than one batch of 32
    with pytest.raises(DataError, match="6 usable items"):
        stage.evaluate_motions(trained_workdir, small, repeats=1, progress=False)


# --------------------------------------------------------------------------------------------
# Commands


def test_cli_eval_is_deterministic(trained_workdir, captioned_data, tmp_path, capsys):
    pred = tmp_path / "pred"
    _write_predictions(captioned_data, pred)
    outs = []
    for k in range(2):
        out = tmp_path / f"r{k}.json"
        args = [
            "eval",
            "motions",
            "--evaluator",
            str(trained_workdir),
            "--data",
            str(captioned_data),
            "--pred",
            str(pred),
            "--repeats",
            "2",
            "--seed",
            "3",
            "--out",
            str(out),
            "--quiet",
        ]
        assert main(args) == 0
        outs.append(json.loads(out.read_text()))
        assert (
            out.with_suffix(".md").read_text().startswith("| Metric | Ground truth | Prediction |")
        )
    assert outs[0] == outs[1]
    assert outs[0]["protocol"]["split"] == "test" and outs[0]["protocol"]["repeats"] == 2
    printed = capsys.readouterr().out
    assert "R-precision Top-1" in printed and f"wrote {tmp_path / 'r1.json'}" in printed
    # Missing predictions: a clear error, exit status 2.
    (pred / "new_joint_vecs" / f"{layout.read_split(captioned_data, 'test')[0]}.npy").unlink()
    assert (
        main(
            [
                "eval",
                "motions",
                "--evaluator",
                str(trained_workdir),
                "--data",
                str(captioned_data),
                "--pred",
                str(pred),
                "--repeats",
                "1",
                "--quiet",
            ]
        )
        == 2
    )
    assert "have no prediction" in capsys.readouterr().err


def test_cli_train_and_overrides(captioned_data, tmp_path, capsys):
    m = TINY_CONFIG.model
    sets = [
        f"model.{k}={getattr(m, k)}"
        for k in (
            "dim_word",
            "dim_movement_enc_hidden",
            "dim_movement_latent",
            "dim_text_hidden",
            "dim_motion_hidden",
            "dim_coemb_hidden",
        )
    ]
    sets += ["lr=0.003", "movement_lr=0.003", "movement_steps=2", "eval_every=2", "log_every=1"]
    argv = [
        "evaluator",
        "train",
        "--data",
        str(captioned_data),
        "--workdir",
        str(tmp_path / "w"),
        "--steps",
        "2",
        "--seed",
        "4",
        "--quiet",
    ] + sum((["--set", s] for s in sets), [])
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "validation (train): top-1" in out and "chance top-1 0.031" in out
    meta = json.loads((tmp_path / "w" / "evaluator" / "evaluator.json").read_text())
    assert (
        meta["provenance"]["steps"] == 4 and meta["model"]["dim_text_hidden"] == m.dim_text_hidden
    )
    assert meta["provenance"]["seed"] == 4 and meta["provenance"]["config"]["lr"] == 0.003
    assert f"fingerprint {load_evaluator(tmp_path / 'w').fingerprint}" in out
    with pytest.raises(ConfigError, match="unknown field 'nope'"):
        configs.apply_overrides(configs.CPU_SMALL, ["model.nope=1"])
    with pytest.raises(ConfigError, match="expected an integer"):
        configs.apply_overrides(configs.CPU_SMALL, ["steps=1.5"])
    assert configs.apply_overrides(configs.PAPER, ["text=vocab", "margin=5"]).margin == 5.0
    assert (
        main(
            [
                "evaluator",
                "train",
                "--data",
                str(captioned_data),
                "--workdir",
                str(tmp_path / "p"),
                "--config",
                "paper",
                "--quiet",
            ]
        )
        == 2
    )  # paper = GloVe, none given
    assert "glove_dir" in capsys.readouterr().err
