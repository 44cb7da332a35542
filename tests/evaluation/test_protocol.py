"""The repeated evaluation protocol (its command: tests/stages/test_evaluator.py)."""

from __future__ import annotations

import numpy as np
import pytest

from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import text_motion as tm
from bmocap_jax.evaluation import metrics, protocol
from bmocap_jax.interop.t2m_evaluator import load_evaluator


@pytest.fixture(scope="module")
def setup(trained_workdir, captioned_data):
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
    noisy = {
        k: v + np.random.default_rng(0).normal(scale=1.0, size=v.shape).astype(np.float32)
        for k, v in features.items()
    }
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
    varied = {
        it.name: [
            features[it.clip_id]
            + rng.normal(scale=0.5, size=features[it.clip_id].shape).astype(np.float32)
            for _ in range(12)
        ]
        for it in items
    }
    zero = protocol.evaluate(
        evaluator, items, features, pred_features=features, mm_samples=same, repeats=2
    )
    assert zero["pred"]["multimodality"]["mean"] == pytest.approx(0.0, abs=1e-5)
    pos = protocol.evaluate(
        evaluator, items, features, pred_features=features, mm_samples=varied, repeats=2
    )
    assert pos["pred"]["multimodality"]["mean"] > 0.0
    assert pos["protocol"]["mm_texts"] == len(items)
    table = protocol.markdown_table(pos)
    assert "| MultiModality ↑ | – |" in table and "| FID ↓ | – |" in table
    rows = [line for line in table.splitlines() if line.startswith("| ")]
    assert (
        sum(r.count("±") for r in rows) == 2 * 5 + 2
    )  # gt and pred for 5 metrics + pred FID and MM


def test_predictions_made_per_repeat_from_the_drawn_captions(setup):
    """A callable prediction is asked once per repeat with that repeat's caption draws; giving
    back each item's own clip reproduces the fixed-prediction result exactly."""
    evaluator, items, features = setup
    calls = []

    def per_repeat(repeat, captions):
        source = tm.TextMotionEvalSource(
            items,
            features,
            evaluator.vocab,
            evaluator.mean,
            evaluator.std,
            seed=0,
            repeat=repeat,
            max_motion_length=evaluator.max_motion_length,
            max_text_len=evaluator.max_text_len,
        )
        assert captions == [source.draws(i)[0] for i in range(len(items))]
        calls.append(repeat)
        return {it.name: features[it.clip_id][it.start : it.stop] for it in items}

    fixed = {it.name: features[it.clip_id][it.start : it.stop] for it in items}
    a = protocol.evaluate(
        evaluator, items, features, pred_features=per_repeat, repeats=2, seed=0, pred_window="full"
    )
    b = protocol.evaluate(
        evaluator, items, features, pred_features=fixed, repeats=2, seed=0, pred_window="full"
    )
    assert calls == [0, 1]
    assert a["pred"] == b["pred"]
