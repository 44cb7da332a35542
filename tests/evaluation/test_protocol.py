"""The repeated evaluation protocol and the `bmocap evaluator` / `bmocap eval` commands."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bmocap_jax.cli.main import main
from bmocap_jax.configs import evaluator as configs
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import text_motion as tm
from bmocap_jax.errors import ConfigError
from bmocap_jax.evaluation import metrics, protocol


@pytest.fixture(scope="module")
def setup(trained_workdir, captioned_data):
    from bmocap_jax.training.evaluator import load_evaluator

    evaluator = load_evaluator(trained_workdir)
    clips = layout.load_split(captioned_data, "test", captions=True).clips
    items = tm.build_eval_items(clips)
    features = {c.id: c.features for c in clips}
    return evaluator, items, features


def test_prediction_equal_to_ground_truth(setup):
    evaluator, items, features = setup
    res = protocol.evaluate(evaluator, items, features, pred_features=features, repeats=3, seed=0)
    assert res["protocol"]["items"] == 36 and res["protocol"]["items_per_repeat"] == 32
    for key in ("r_precision_top1", "r_precision_top3", "mm_dist", "diversity"):
        assert res["pred"][key]["values"] == res["gt"][key]["values"], key
    assert max(abs(v) for v in res["pred"]["fid"]["values"]) < 1e-4
    entry = res["gt"]["r_precision_top1"]
    mean, ci, std = metrics.mean_ci(entry["values"])
    assert (entry["mean"], entry["ci95"], entry["std"]) == (mean, ci, std)
    assert len(entry["values"]) == 3
    # Repeats reshuffle batches and captions/crops: the values are not all the same.
    assert len(set(res["gt"]["mm_dist"]["values"])) > 1


def test_seed_determinism_and_perturbed_predictions(setup):
    evaluator, items, features = setup
    noisy = {k: v + np.random.default_rng(0).normal(scale=1.0, size=v.shape).astype(np.float32) for k, v in features.items()}
    a = protocol.evaluate(evaluator, items, features, pred_features=noisy, repeats=2, seed=5)
    b = protocol.evaluate(evaluator, items, features, pred_features=noisy, repeats=2, seed=5)
    c = protocol.evaluate(evaluator, items, features, repeats=2, seed=6)
    assert a == b
    assert a["gt"]["mm_dist"]["values"] != c["gt"]["mm_dist"]["values"]
    assert min(a["pred"]["fid"]["values"]) > 0.01
    assert "pred" not in c or not c["pred"]


def test_multimodality(setup):
    evaluator, items, features = setup
    rng = np.random.default_rng(1)
    same = {it.name: [features[it.clip_id]] * 10 for it in items}
    varied = {it.name: [features[it.clip_id] + rng.normal(scale=0.5, size=features[it.clip_id].shape).astype(np.float32)
                        for _ in range(12)] for it in items}
    zero = protocol.evaluate(evaluator, items, features, pred_features=features, mm_samples=same, repeats=2)
    assert zero["pred"]["multimodality"]["mean"] == pytest.approx(0.0, abs=1e-5)
    pos = protocol.evaluate(evaluator, items, features, pred_features=features, mm_samples=varied, repeats=2)
    assert pos["pred"]["multimodality"]["mean"] > 0.0
    assert pos["protocol"]["mm_texts"] == len(items)
    table = protocol.markdown_table(pos)
    assert "| MultiModality ↑ | – |" in table and "| FID ↓ | – |" in table
    rows = [line for line in table.splitlines() if line.startswith("| ")]
    assert sum(r.count("±") for r in rows) == 2 * 5 + 2  # gt and pred for 5 metrics + pred FID and MM


def test_cli_eval_is_deterministic(trained_workdir, captioned_data, tmp_path, capsys):
    pred = tmp_path / "pred"
    for cid in layout.read_split(captioned_data, "test"):
        x = layout.load_features(captioned_data, cid)
        layout.write_clip(pred, cid, features=x[:-3] * 0.9)  # shorter and scaled: a "reconstruction"
    outs = []
    for k in range(2):
        out = tmp_path / f"r{k}.json"
        args = ["eval", "motions", "--evaluator", str(trained_workdir), "--data", str(captioned_data),
                "--pred", str(pred), "--repeats", "2", "--seed", "3", "--out", str(out), "--quiet"]
        assert main(args) == 0
        outs.append(json.loads(out.read_text()))
        assert out.with_suffix(".md").read_text().startswith("| Metric | Ground truth | Prediction |")
    assert outs[0] == outs[1]
    assert outs[0]["protocol"]["split"] == "test" and outs[0]["protocol"]["repeats"] == 2
    assert "R-precision Top-1" in capsys.readouterr().out
    # Missing predictions: a clear error, exit status 2.
    (pred / "new_joint_vecs" / f"{layout.read_split(captioned_data, 'test')[0]}.npy").unlink()
    assert main(["eval", "motions", "--evaluator", str(trained_workdir), "--data", str(captioned_data),
                 "--pred", str(pred), "--repeats", "1", "--quiet"]) == 2
    assert "have no prediction" in capsys.readouterr().err


def test_cli_train_and_overrides(captioned_data, tmp_path, tiny_config, capsys):
    m = tiny_config.model
    sets = [f"model.{k}={getattr(m, k)}" for k in ("dim_word", "dim_movement_enc_hidden", "dim_movement_latent",
                                                   "dim_text_hidden", "dim_motion_hidden", "dim_coemb_hidden")]
    sets += ["lr=0.003", "movement_lr=0.003", "movement_steps=2", "eval_every=2", "log_every=1"]
    argv = ["evaluator", "train", "--data", str(captioned_data), "--workdir", str(tmp_path / "w"), "--steps", "2",
            "--seed", "4", "--quiet"] + sum((["--set", s] for s in sets), [])
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "validation (train): top-1" in out and "chance top-1 0.031" in out
    meta = json.loads((tmp_path / "w" / "evaluator" / "evaluator.json").read_text())
    assert meta["provenance"]["steps"] == 4 and meta["model"]["dim_text_hidden"] == m.dim_text_hidden
    with pytest.raises(ConfigError, match="unknown field 'nope'"):
        configs.apply_overrides(configs.CPU_SMALL, ["model.nope=1"])
    with pytest.raises(ConfigError, match="expected an integer"):
        configs.apply_overrides(configs.CPU_SMALL, ["steps=1.5"])
    assert configs.apply_overrides(configs.PAPER, ["text=vocab", "margin=5"]).margin == 5.0
    assert main(["evaluator", "train", "--data", str(captioned_data), "--workdir", str(tmp_path / "p"),
                 "--config", "paper", "--quiet"]) == 2  # paper = GloVe, none given
    assert "glove_dir" in capsys.readouterr().err
