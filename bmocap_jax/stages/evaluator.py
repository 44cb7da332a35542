"""The text-motion evaluator stage: train one on any HumanML3D-layout dataset with captions
(`train_evaluator`, two stages on the shared `infra.loop.run_steps`, resumable at any step), and
evaluate motions with one (`evaluate_motions`, the `bmocap eval motions` protocol run).
The recipe and the protocol: docs/evaluation.md.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable, Sequence
from functools import lru_cache, partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax import fileio
from bmocap_jax import rng as rngs
from bmocap_jax.configs import evaluator as configs
from bmocap_jax.configs.evaluator import EvaluatorTrainConfig, to_dict, train_config_from_dict
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import text_motion as tm
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.evaluation import metrics, protocol, training
from bmocap_jax.evaluation.inference import Evaluator
from bmocap_jax.features.normalization import Normalizer, group_averaged_stats
from bmocap_jax.infra import distributed, loop, sharding
from bmocap_jax.infra.checkpointing import Checkpointer, abstract_like
from bmocap_jax.infra.compiler import TRAIN_STEP_OPTIONS
from bmocap_jax.infra.logging import JsonlLogger, write_run_metadata
from bmocap_jax.infra.state import TrainState
from bmocap_jax.interop.t2m_evaluator import load_evaluator, save_evaluator

CHECKPOINTS = "checkpoints"
LOG = "log.jsonl"
EVALUATOR_DIR = "evaluator"
EVAL_BATCH = 32  # R-precision batches of the protocol, whatever the training batch size
MOVEMENT_KEYS = ("windows",)
MATCH_KEYS = ("word_ids", "pos_ids", "sent_len", "motion", "length", "shift")
# Fields a resumed run must share with its checkpoint (the rest is steps and bookkeeping).
RESUME_FIELDS = (
    "model",
    "text",
    "glove_dir",
    "min_word_count",
    "split",
    "feat_bias",
    "movement_steps",
)


# --------------------------------------------------------------------------------------------
# Training data and batches


@dataclasses.dataclass
class TrainingData:
    items: list[tm.EvalItem]
    val_items: list[tm.EvalItem]
    features: dict[str, np.ndarray]
    mean: np.ndarray
    std: np.ndarray
    vocab: tm.Vocabulary
    glove_vectors: np.ndarray | None
    stats_source: str


def _load_items(
    data_dir: Path, split: str, cfg: EvaluatorTrainConfig, required: bool
) -> tuple[list, dict]:
    try:
        result = layout.load_split(data_dir, split, captions=True)
    except DataError:
        if required:
            raise
        return [], {}
    if result.problems:
        print(f"evaluator data [{split}]: {result.summary()}", file=sys.stderr)
    items = tm.build_eval_items(result.clips, cfg.min_motion_len, cfg.max_motion_len)
    return items, {c.id: c.features for c in result.clips}


def prepare_training_data(
    data_dir: str | Path, cfg: EvaluatorTrainConfig, vocab: tm.Vocabulary | None = None
) -> TrainingData:
    """Items of the training and validation splits, the evaluator-scaled statistics (the dataset's
    Mean/Std, else computed on the training split) and the vocabulary (GloVe's, `vocab`, or built
    from the training captions)."""
    data_dir = Path(data_dir)
    items, feats = _load_items(data_dir, cfg.split, cfg, required=True)
    if len(items) < cfg.batch_size:
        raise DataError(
            f"{data_dir} [{cfg.split}]: {len(items)} usable text-motion items "
            f"({cfg.min_motion_len} <= frames < {cfg.max_motion_len}, with captions); "
            f"training needs at least batch_size = {cfg.batch_size}"
        )
    val_items, val_feats = _load_items(data_dir, cfg.val_split, cfg, required=False)
    feats.update(val_feats)
    try:
        mean, std = layout.load_mean_std(data_dir)
        source = "Mean.npy/Std.npy of the dataset"
    except DataError:
        train_ids = {it.clip_id for it in items}
        stack = np.concatenate([feats[i] for i in sorted(train_ids)])
        mean, std = group_averaged_stats(stack)
        source = "computed from the training split"
    scaled = Normalizer.evaluator_scaled(mean, std, cfg.feat_bias)
    glove = None
    if cfg.text == "glove":
        if not cfg.glove_dir:
            raise ConfigError(
                "text='glove' needs the official GloVe files: --set glove_dir=DIR (folder "
                "with our_vab_data.npy, our_vab_words.pkl, our_vab_idx.pkl), or --set text=vocab "
                "to learn a vocabulary"
            )
        vocab_g, glove = tm.load_glove(cfg.glove_dir)
        if glove.shape[1] != cfg.model.dim_word:
            raise ConfigError(
                f"GloVe vectors are {glove.shape[1]}-d but model.dim_word = {cfg.model.dim_word}"
            )
        vocab = vocab_g
    elif cfg.text == "vocab":
        if vocab is None:
            vocab = tm.build_vocabulary(
                (c for it in items for c in it.captions), cfg.min_word_count
            )
    else:
        raise ConfigError(f"text must be 'glove' or 'vocab', got {cfg.text!r}")
    return TrainingData(
        items,
        val_items,
        feats,
        np.asarray(scaled.mean),
        np.asarray(scaled.std),
        vocab,
        glove,
        source,
    )


def contrastive_batch(
    data: TrainingData,
    cfg: EvaluatorTrainConfig,
    seed: int,
    step: int,
    items: Sequence[tm.EvalItem] | None = None,
    indices: np.ndarray | None = None,
) -> dict:
    """One co-embedding batch of step `step` (protocol crops) plus the mismatch shift."""
    items = data.items if items is None else items
    rng = np.random.default_rng([seed, rngs.stream_id("data"), step])
    if indices is None:
        indices = rng.choice(len(items), cfg.batch_size, replace=len(items) < cfg.batch_size)
    src = tm.TextMotionEvalSource(
        items,
        data.features,
        data.vocab,
        data.mean,
        data.std,
        seed=seed,
        repeat=step,
        max_motion_length=cfg.max_motion_length,
        unit_length=cfg.model.unit_length,
        max_text_len=cfg.max_text_len,
    )
    batch = tm.collate([src[int(i)] for i in indices])
    batch["shift"] = np.int32(rng.integers(1, cfg.batch_size))
    return batch


def movement_batch(data: TrainingData, cfg: EvaluatorTrainConfig, seed: int, step: int) -> dict:
    """{'windows': (B, window, D)} normalised random windows for the movement auto-encoder."""
    rng = np.random.default_rng([seed, rngs.stream_id("data"), step])
    w = cfg.movement_window
    out = np.zeros((cfg.movement_batch_size, w, cfg.model.dim_pose), np.float32)
    picks = rng.integers(len(data.items), size=cfg.movement_batch_size)
    for row, k in enumerate(picks):
        it = data.items[int(k)]
        x = data.features[it.clip_id][it.start : it.stop]
        start = int(rng.integers(0, max(x.shape[0] - w, 0) + 1))
        out[row] = tm.normalize_pad(x[start : start + w], data.mean, data.std, w)
    return {"windows": out}


class StepBatches:
    """The batch source of `run_steps` for batches keyed by the step: `next` gives the batch of
    `step` and moves on; the state to checkpoint is the next step."""

    def __init__(self, make: Callable[[int], dict], step: int):
        self.make = make
        self.step = step

    def __iter__(self) -> StepBatches:
        return self

    def __next__(self) -> dict:
        batch = self.make(self.step)
        self.step += 1
        return batch

    def get_state(self) -> dict:
        return {"step": self.step}


# --------------------------------------------------------------------------------------------
# Compiled steps (cached on the frozen settings they depend on)


@lru_cache(maxsize=4)
def _movement_step(settings: training.StepSettings, seed: int):
    step = partial(training.movement_step, settings=settings, seed=seed)
    return jax.jit(step, donate_argnums=0, compiler_options=TRAIN_STEP_OPTIONS)


@lru_cache(maxsize=4)
def _match_steps(settings: training.StepSettings):
    """(train step, eval forward) of the co-embedding stage."""
    return (
        jax.jit(partial(training.match_step, settings=settings), donate_argnums=0,
                compiler_options=TRAIN_STEP_OPTIONS),
        jax.jit(partial(training.match_forward, settings=settings)),
    )


# --------------------------------------------------------------------------------------------
# Validation and training


def validate(
    match_eval, state: TrainState, data: TrainingData, cfg: EvaluatorTrainConfig, seed: int,
    place: Callable = lambda tree: tree,
) -> dict:
    """Validation loss and R-precision (batches of 32) on fixed validation items (train items if
    the validation split has fewer than 32); {} when neither has 32 items. `place` puts the word
    vectors and each batch where the state is (replicated on a mesh over several processes)."""
    items = data.val_items if len(data.val_items) >= EVAL_BATCH else data.items
    if len(items) < EVAL_BATCH:
        return {}
    glove = place(None if data.glove_vectors is None else jnp.asarray(data.glove_vectors))
    n_batches = max(1, min(cfg.eval_batches, len(items) // EVAL_BATCH))
    order = np.random.default_rng([seed, rngs.stream_id("eval")]).permutation(len(items))
    losses, texts, motions = [], [], []
    for b in range(n_batches):
        idx = order[b * EVAL_BATCH : (b + 1) * EVAL_BATCH]
        batch = place(contrastive_batch(data, cfg, seed, b, items=items, indices=idx))
        loss, (_, t, m) = match_eval(state.params, batch, glove)
        losses.append(float(loss))
        texts.append(np.asarray(t))
        motions.append(np.asarray(m))
    t, m = np.concatenate(texts), np.concatenate(motions)
    rp = metrics.r_precision(t, m, EVAL_BATCH, 3)
    return {
        "val_loss": float(np.mean(losses)),
        "val_top1": float(rp[0]),
        "val_top3": float(rp[2]),
        "val_mm_dist": metrics.mm_dist(t, m),
        "val_split": "val" if items is data.val_items else "train",
    }


def _check_resume(saved: dict, cfg: EvaluatorTrainConfig, where: Path) -> None:
    if not saved:
        return
    old = train_config_from_dict(saved)
    for name in RESUME_FIELDS:
        if getattr(old, name) != getattr(cfg, name):
            raise ConfigError(
                f"{where}: the checkpoint was trained with {name} = {getattr(old, name)!r}, "
                f"now {getattr(cfg, name)!r}; "
                "use a new --workdir (only steps and bookkeeping may change on resume)"
            )


def _evaluator_mesh(cfg: EvaluatorTrainConfig):
    """(mesh, place): one device in a single process (the evaluator is small, its batches
    too); over several processes, the global mesh with the state and every whole batch
    replicated on it (`place`), each process feeding its rows of the training batches."""
    if jax.process_count() == 1:
        return sharding.make_mesh(1), lambda tree: tree
    mesh = sharding.training_mesh(None, cfg.batch_size, cfg.movement_batch_size)
    return mesh, lambda tree: sharding.put_replicated(tree, mesh)


def train_evaluator(
    data_dir: str | Path,
    workdir: str | Path,
    cfg: EvaluatorTrainConfig,
    seed: int = 0,
    progress: bool = True,
) -> Evaluator:
    """Train (or resume) an evaluator in `workdir`; the result goes to WORKDIR/evaluator/ and is
    returned as loaded from there."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    vocab_path = workdir / "vocab.json"
    vocab = (
        tm.Vocabulary(tuple(fileio.read_json(vocab_path))) if vocab_path.is_file() else None
    )
    data = prepare_training_data(data_dir, cfg, vocab)
    if cfg.text == "vocab" and vocab is None and distributed.is_primary():
        fileio.write_json(vocab_path, list(data.vocab.words))
    settings = training.StepSettings.from_config(cfg)
    glove = None if data.glove_vectors is None else jnp.asarray(data.glove_vectors)
    state = training.init_state(
        settings, rngs.stream_key(seed, "params"), len(data.vocab) if glove is None else None
    )
    total = cfg.movement_steps + cfg.steps
    config_dict = to_dict(cfg)
    ckpt = Checkpointer(workdir / CHECKPOINTS)
    start = 0
    if ckpt.latest_step() is not None:
        _check_resume(ckpt.read_config(), cfg, workdir)
        state, data_state, _ = ckpt.restore(abstract_like(state))
        start = int(data_state.get("step", int(state.step)))
    if distributed.is_primary():
        write_run_metadata(workdir, config_dict, seed)
        if start:
            with JsonlLogger(workdir / LOG) as log:
                log.log({"event": "resume", "step": start})

    mesh, place = _evaluator_mesh(cfg)
    state, glove = place(state), place(glove)
    common = dict(
        log_path=workdir / LOG,
        log_every=cfg.log_every,
        checkpoint_every=cfg.save_every,
        save=lambda done, st, data_state: ckpt.save(done, st, data_state, config_dict),
        desc="evaluator",
        progress=progress,
        total=total,
        require_finite="loss",
    )
    if start < cfg.movement_steps:
        batches = StepBatches(
            lambda step: distributed.local_rows(movement_batch(data, cfg, seed, step)), start
        )
        state, _ = loop.run_steps(
            _movement_step(settings, seed),
            state,
            batches,
            mesh,
            start=start,
            end=cfg.movement_steps,
            batch_keys=MOVEMENT_KEYS,
            log_fields={"stage": "movement"},
            postfix=lambda m: {"stage": "movement", "loss": f"{m['loss']:.4f}"},
            **common,
        )
    match_step, match_eval = _match_steps(settings)
    validation: dict = {}

    def evaluate(done: int, st: TrainState) -> dict:
        nonlocal validation
        validation = validate(match_eval, st, data, cfg, seed, place)
        return {"stage": "val", **validation} if validation else {}

    match_start = max(start, cfg.movement_steps)
    if match_start < total:
        batches = StepBatches(
            lambda step: distributed.local_rows(contrastive_batch(data, cfg, seed, step)),
            match_start,
        )
        state, _ = loop.run_steps(
            match_step,
            state,
            batches,
            mesh,
            start=match_start,
            end=total,
            batch_keys=MATCH_KEYS,
            step_args=(glove,),
            log_fields={"stage": "match"},
            evaluate=evaluate,
            evaluate_every=cfg.eval_every,
            postfix=lambda m: {"stage": "match", "loss": f"{m['loss']:.4f}"},
            **common,
        )
    ckpt.close()
    if not validation and cfg.steps > 0:
        validation = validate(match_eval, state, data, cfg, seed, place)
    params = jax.tree.map(np.asarray, state.params)
    table = params["word_embedding"] if data.glove_vectors is None else data.glove_vectors
    provenance = {
        "source": "bmocap evaluator train",
        "data": Path(data_dir).name,
        "seed": seed,
        "steps": int(state.step),
        "stats": data.stats_source,
        "feat_bias": cfg.feat_bias,
        "validation": validation,
        "config": config_dict,
    }
    out = workdir / EVALUATOR_DIR
    if distributed.is_primary():
        save_evaluator(
            out,
            params["evaluator"],
            cfg.model,
            data.vocab,
            table,
            data.mean,
            data.std,
            text_kind=cfg.text,
            max_text_len=cfg.max_text_len,
            max_motion_length=cfg.max_motion_length,
            provenance=provenance,
        )
    distributed.barrier("evaluator written")
    return load_evaluator(out)


def train_from_preset(
    data_dir: str | Path,
    workdir: str | Path,
    config: str = "cpu_small",
    overrides: Sequence[str] = (),
    steps: int | None = None,
    seed: int = 0,
    progress: bool = True,
) -> Evaluator:
    """`bmocap evaluator train`: a preset or experiment file, dotted overrides and the
    co-embedding `steps` -> `train_evaluator`."""
    cfg = configs.apply_overrides(configs.get_config(config), list(overrides))
    if steps is not None:
        cfg = dataclasses.replace(cfg, steps=steps)
    return train_evaluator(data_dir, workdir, cfg, seed=seed, progress=progress)


# --------------------------------------------------------------------------------------------
# Evaluating motions


def evaluate_motions(
    evaluator_path: str | Path,
    data_dir: str | Path,
    pred_dir: str | Path | None = None,
    *,
    split: str = "test",
    pred_window: str = "match",
    repeats: int = 20,
    seed: int = 0,
    out: str | Path | None = None,
    progress: bool = True,
) -> tuple[dict, str]:
    """`bmocap eval motions`: the protocol on a split's ground truth (and predictions in the
    HumanML3D layout with the same ids) -> (results, Markdown table); with `out`, the results
    are written to OUT (JSON) and the table beside it (OUT with suffix .md)."""
    evaluator = load_evaluator(evaluator_path)
    loaded = layout.load_split(data_dir, split, captions=True)
    if loaded.problems:
        print(f"eval data [{split}]: {loaded.summary()}", file=sys.stderr)
    items = tm.build_eval_items(loaded.clips)
    if len(items) < EVAL_BATCH:
        raise DataError(
            f"{data_dir} [{split}]: {len(items)} usable items (40 <= frames < 200, with "
            f"captions); the protocol needs at least one batch of {EVAL_BATCH}"
        )
    features = {c.id: c.features for c in loaded.clips}
    pred = mm = None
    if pred_dir is not None:
        pred = tm.load_predictions(pred_dir, items, pred_window)
        mm = tm.load_mm_samples(pred_dir, items) or None
    results = protocol.evaluate(
        evaluator,
        items,
        features,
        pred,
        mm,
        repeats=repeats,
        seed=seed,
        pred_window=pred_window,
        progress=progress,
    )
    results["protocol"].update(
        {
            "split": split,
            "data": str(data_dir),
            "pred": None if pred_dir is None else str(pred_dir),
            "evaluator": str(evaluator_path),
            "evaluator_fingerprint": evaluator.fingerprint,
            "evaluator_source": evaluator.meta.get("provenance", {}).get("source"),
        }
    )
    table = protocol.markdown_table(results)
    if out is not None:
        out = Path(out)
        fileio.write_json(out, results)
        fileio.write_text(out.with_suffix(".md"), table)
    return results, table
