"""The HumanML3D text-to-motion evaluation protocol: repeats with random captions and crops,
batches of 32, R-precision, FID, MM-Dist, Diversity and MultiModality with 95% intervals, and a
Markdown table. No file IO (`stages.evaluator.evaluate_motions` reads the folders); the steps and
the deliberate differences from the reference: docs/evaluation.md ("The evaluation protocol").
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Protocol

import jax
import numpy as np

from bmocap_jax import rng as rngs
from bmocap_jax.data import text_motion as tm
from bmocap_jax.evaluation import metrics

METRIC_ORDER = (
    ("r_precision_top1", "R-precision Top-1 ↑"),
    ("r_precision_top2", "R-precision Top-2 ↑"),
    ("r_precision_top3", "R-precision Top-3 ↑"),
    ("fid", "FID ↓"),
    ("mm_dist", "MM-Dist ↓"),
    ("diversity", "Diversity →"),
    ("multimodality", "MultiModality ↑"),
)


class EmbeddingModel(Protocol):
    """What the loop needs from an evaluator (`evaluation.inference.Evaluator` provides it)."""

    vocab: tm.Vocabulary
    mean: np.ndarray | None
    std: np.ndarray | None
    max_text_len: int
    max_motion_length: int

    def embed_text_ids(self, word_ids, pos_ids, sent_len) -> np.ndarray: ...

    def embed_motion_batch_normalized(self, motion_norm, lengths) -> np.ndarray: ...


def _diversity_pairs(n: int, wanted: int) -> int:
    times = wanted if n > wanted else min(100, wanted)
    return times if n > times else n - 1


def _embed_mm(evaluator: EmbeddingModel, samples: Sequence[np.ndarray]) -> np.ndarray:
    """Unnormalised samples of one text, each cut to max_motion_length -> embeddings (R, D)."""
    motions = [np.asarray(s, np.float32)[: evaluator.max_motion_length] for s in samples]
    t = evaluator.max_motion_length
    padded = np.stack([tm.normalize_pad(m, evaluator.mean, evaluator.std, t) for m in motions])
    lengths = np.array([m.shape[0] for m in motions], np.int32)
    return evaluator.embed_motion_batch_normalized(padded, lengths)


def unit_length(evaluator: EmbeddingModel) -> int:
    """Frames per step of the evaluator's motion encoder (crop lengths are multiples of it)."""
    return int(getattr(getattr(evaluator, "model", None), "unit_length", tm.UNIT_LENGTH))


def evaluate(
    evaluator: EmbeddingModel,
    items: Sequence[tm.EvalItem],
    features: Mapping[str, np.ndarray],
    pred_features: Mapping[str, np.ndarray] | None = None,
    mm_samples: Mapping[str, Sequence[np.ndarray]] | None = None,
    repeats: int = 20,
    seed: int = 0,
    batch_size: int = 32,
    diversity_pairs: int = 300,
    mm_pairs: int = 10,
    pred_window: str = "match",
    progress: bool = False,
) -> dict:
    """Run the protocol; returns {'gt': {metric: summary}, 'pred': {...}, 'protocol': {...}}.

    `features`: clip id -> (T, D) unnormalised ground truth; `pred_features`: clip id (or item
    name) -> (T, D) predictions (see TextMotionEvalSource for `pred_window`), or a function
    (repeat, caption index of each item) -> such a mapping, called once per repeat (generators:
    every repeat generates the test set anew from the captions that repeat draws);
    `mm_samples`: item name (or clip id) -> list of (T, D) samples for MultiModality. A summary is
    {'mean', 'ci95', 'std', 'values'}.
    """
    from tqdm import tqdm

    n = len(items)
    n_used = (n // batch_size) * batch_size
    if n_used == 0:
        raise ValueError(f"{n} evaluation items: need at least one batch of {batch_size}")
    unit = unit_length(evaluator)
    mm_embs = None
    if mm_samples:
        mm_embs = {}
        for it in items:
            s = mm_samples.get(it.name, mm_samples.get(it.clip_id))
            if s is not None and len(s) >= mm_pairs:
                mm_embs[it.name] = _embed_mm(evaluator, s)
    values: dict[str, dict[str, list[float]]] = {"gt": {}, "pred": {}}
    div_pairs = _diversity_pairs(n_used, diversity_pairs)
    for r in tqdm(range(repeats), desc="eval repeats", disable=not progress):
        key = rngs.stream_key(seed, "eval", r)

        def make_source(preds, r=r):
            return tm.TextMotionEvalSource(
                items,
                features,
                evaluator.vocab,
                evaluator.mean,
                evaluator.std,
                seed=seed,
                repeat=r,
                pred_features=preds,
                pred_window=pred_window,
                max_motion_length=evaluator.max_motion_length,
                unit_length=unit,
                max_text_len=evaluator.max_text_len,
            )

        preds = pred_features
        if callable(pred_features):  # generations made anew for this repeat's captions
            probe = make_source(None)
            preds = pred_features(r, [probe.draws(i)[0] for i in range(n)])
        source = make_source(preds)
        order = np.asarray(jax.random.permutation(jax.random.fold_in(key, 0), n))[:n_used]
        text, gt, pred = _embed_repeat(
            evaluator, source, order, batch_size, pred_features is not None
        )
        _record(
            values["gt"], _retrieval(text, gt, batch_size, div_pairs, jax.random.fold_in(key, 1))
        )
        if pred_features is not None:
            row = _retrieval(text, pred, batch_size, div_pairs, jax.random.fold_in(key, 1))
            row["fid"] = metrics.fid(gt, pred)
            _record(values["pred"], row)
        if mm_embs:
            used = [items[int(i)].name for i in order if items[int(i)].name in mm_embs]
            if used:
                r_min = min(mm_embs[u].shape[0] for u in used)
                stack = np.stack([mm_embs[u][:r_min] for u in used])
                values["pred"].setdefault("multimodality", []).append(
                    metrics.multimodality(stack, mm_pairs, jax.random.fold_in(key, 3))
                )
    out = {side: {k: summary(v) for k, v in vals.items()} for side, vals in values.items()}
    out["protocol"] = {
        "repeats": repeats,
        "seed": seed,
        "batch_size": batch_size,
        "items": n,
        "items_per_repeat": n_used,
        "diversity_pairs": div_pairs,
        "mm_pairs": mm_pairs,
        "pred_window": pred_window if pred_features is not None else None,
        "mm_texts": 0 if not mm_embs else len(mm_embs),
    }
    return out


def _embed_repeat(
    evaluator: EmbeddingModel,
    source: tm.TextMotionEvalSource,
    order: np.ndarray,
    batch_size: int,
    with_pred: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Text, ground-truth and predicted embeddings of the items in `order`, one batch in memory
    at a time."""
    texts, gts, preds = [], [], []
    for start in range(0, len(order), batch_size):
        batch = tm.collate([source[int(i)] for i in order[start : start + batch_size]])
        texts.append(
            evaluator.embed_text_ids(batch["word_ids"], batch["pos_ids"], batch["sent_len"])
        )
        gts.append(evaluator.embed_motion_batch_normalized(batch["motion"], batch["length"]))
        if with_pred:
            preds.append(
                evaluator.embed_motion_batch_normalized(batch["pred_motion"], batch["pred_length"])
            )
    return np.concatenate(texts), np.concatenate(gts), np.concatenate(preds) if with_pred else None


def _retrieval(
    text: np.ndarray, motion: np.ndarray, batch_size: int, div_pairs: int, key
) -> dict[str, float]:
    rp = metrics.r_precision(text, motion, batch_size, 3)
    return {
        "r_precision_top1": float(rp[0]),
        "r_precision_top2": float(rp[1]),
        "r_precision_top3": float(rp[2]),
        "mm_dist": metrics.mm_dist(text, motion),
        "diversity": metrics.diversity(motion, div_pairs, key, small_n_pairs=div_pairs),
    }


def _record(store: dict[str, list[float]], row: dict[str, float]) -> None:
    for k, v in row.items():
        store.setdefault(k, []).append(float(v))


def summary(values: Sequence[float]) -> dict:
    mean, ci, std = metrics.mean_ci(values)
    return {"mean": mean, "ci95": ci, "std": std, "values": [float(v) for v in values]}


def _cell(entry: dict | None, digits: int) -> str:
    if entry is None:
        return "–"
    return f"{entry['mean']:.{digits}f} ± {entry['ci95']:.{digits}f}"


def markdown_table(results: dict, digits: int = 3, pred_name: str = "Prediction") -> str:
    """Metric rows, 'mean ± 95% half-width' cells, ground truth and prediction columns."""
    has_pred = bool(results.get("pred"))
    head = "| Metric | Ground truth |" + (f" {pred_name} |" if has_pred else "")
    rule = "|---|---:|" + ("---:|" if has_pred else "")
    lines = [head, rule]
    for key, label in METRIC_ORDER:
        gt, pred = results.get("gt", {}).get(key), results.get("pred", {}).get(key)
        if gt is None and pred is None:
            continue
        row = f"| {label} | {_cell(gt, digits)} |"
        if has_pred:
            row += f" {_cell(pred, digits)} |"
        lines.append(row)
    p = results.get("protocol", {})
    lines.append("")
    lines.append(
        f"{p.get('repeats')} repeats (seed {p.get('seed')}), "
        f"{p.get('items_per_repeat')} of {p.get('items')} items "
        f"per repeat in batches of {p.get('batch_size')}; mean ± 1.96·std/√repeats."
    )
    return "\n".join(lines) + "\n"
