"""Training, evaluation and use of the trajectory-recovery model (`synthesis.trajectory`).

A workdir holds `checkpoints/` (orbax: train state + normaliser, data-iterator state, config),
`log.jsonl` and `run.json` (resolved config, seed, git commit, library versions, data folder).
A run in a workdir that has checkpoints resumes from the latest one, bit-identically: the
dropout key of step s is fold_in(stream_key(seed, 'dropout'), s) and grain's iterator state is
saved with the model.

Data: random windows of `data.min_window..max_window` feature rows (the whole clip when it is
shorter), zero-padded to `max_window` with a mask; optionally a share `data.start_probability` of them
starts at the clip's first row (recovery runs on whole clips from row 0, whose yaw rate holds
the reference encoding's heading jump; 0.5 did not help on the embedded data, so the default is 0). The normaliser is computed from the training
split after the input transform (`synthesis.trajectory.transform_features`), with HumanML3D's
group-averaged std, so any HumanML3D-layout folder works (its Mean.npy/Std.npy are not used).

Evaluation integrates whole clips from frame 0 with the codec (`root_rotation_and_position`)
and compares with the ground truth: the model, the zero-velocity baseline (yaw rate 0, planar
velocity 0, height = the training mean root height, i.e. the normaliser's mean) and, for
reference, the zero-velocity baseline with each clip's own mean height (an oracle for height).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from functools import lru_cache, partial
from pathlib import Path

import grain
import jax
import jax.numpy as jnp
import numpy as np
import optax

from bmocap_jax import rng
from bmocap_jax.configs import base as config_base
from bmocap_jax.configs.trajectory import (
    LossConfig,
    ModelConfig,
    OptimConfig,
    TrajectoryConfig,
    config_from_dict,
)
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data.sources import FeatureClips, bucket_length, pad_clips
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.features.humanml3d import FEATURE_DIM, LAYOUT
from bmocap_jax.features.normalization import Normalizer, group_averaged_stats
from bmocap_jax.synthesis import trajectory as traj
from bmocap_jax.training import checkpointing, loop, sharding
from bmocap_jax.training.logging import truncate_jsonl, write_run_metadata
from bmocap_jax.training.state import TrainState

Array = jax.Array
CHECKPOINTS = "checkpoints"
LOG = "log.jsonl"


# --------------------------------------------------------------------------------------------
# Pure steps


def build_model(cfg: ModelConfig) -> traj.TrajectoryTransformer:
    return traj.TrajectoryTransformer(width=cfg.width, depth=cfg.depth, heads=cfg.heads, mlp_dim=cfg.mlp_dim,
                                      head_hidden=cfg.head_hidden, dropout=cfg.dropout, causal=cfg.causal)


def check_model_config(cfg: ModelConfig) -> None:
    if cfg.width % cfg.heads:
        raise ConfigError(f"model.width {cfg.width} is not divisible by model.heads {cfg.heads}")
    unknown = sorted(set(cfg.dropped_inputs) - set(traj.BODY_GROUPS))
    if unknown:
        raise ConfigError(f"model.dropped_inputs: unknown groups {unknown}; groups are {', '.join(traj.BODY_GROUPS)}")


def learning_rate_schedule(cfg: OptimConfig, total_steps: int):
    """Linear warm-up to lr over `warmup_steps`, then cosine decay to lr x final_lr_fraction."""

    def schedule(step):
        step = jnp.asarray(step, jnp.float32)
        warm = jnp.minimum((step + 1.0) / max(cfg.warmup_steps, 1), 1.0)
        span = max(total_steps - cfg.warmup_steps, 1)
        frac = jnp.clip((step - cfg.warmup_steps) / span, 0.0, 1.0)
        cosine = cfg.final_lr_fraction + (1 - cfg.final_lr_fraction) * 0.5 * (1 + jnp.cos(jnp.pi * frac))
        return cfg.lr * warm * cosine

    return schedule


def make_optimizer(cfg: OptimConfig, total_steps: int) -> optax.GradientTransformation:
    adamw = optax.adamw(learning_rate_schedule(cfg, total_steps), b1=cfg.b1, b2=cfg.b2, eps=1e-8,
                        weight_decay=cfg.weight_decay)
    return optax.chain(optax.clip_by_global_norm(cfg.clip_norm), adamw) if cfg.clip_norm > 0 else adamw


def init_state(model: traj.TrajectoryTransformer, tx: optax.GradientTransformation, seed: int, window: int) -> TrainState:
    x = jnp.zeros((1, window, traj.BODY_DIM), jnp.float32)
    params = model.init({"params": rng.stream_key(seed, "params")}, x)["params"]
    return TrainState.create(params, tx)


def train_step(
    state: TrainState,
    batch: dict,
    normalizer: Normalizer,
    *,
    model: traj.TrajectoryTransformer,
    tx: optax.GradientTransformation,
    loss: LossConfig,
    seed: int,
    relative_velocity: bool = True,
    dropped: tuple[str, ...] = (),
    schedule=None,
) -> tuple[TrainState, dict]:
    """One step on {'features': (B, T, 263) unnormalised, 'mask': (B, T) bool}."""
    feats, mask = batch["features"], batch["mask"]
    x = traj.model_inputs(feats[..., LAYOUT.body], normalizer, relative_velocity, dropped)
    target = feats[..., LAYOUT.root]
    key = jax.random.fold_in(rng.stream_key(seed, "dropout"), state.step)
    weights = jnp.array([loss.yaw_weight, loss.velocity_weight, loss.velocity_weight, loss.height_weight])

    def loss_fn(params):
        pred = model.apply({"params": params}, x, mask, train=True, rngs={"dropout": key})
        return traj.root_loss(pred, target, mask, normalizer, kind=loss.kind, beta=loss.beta,
                              dim_weights=weights, trajectory_weight=loss.trajectory_weight)

    (total, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    new_state = state.apply_gradients(grads, tx)
    metrics = {"loss": total, **parts, "grad_norm": optax.tree.norm(grads),
               "lr": schedule(state.step) if schedule is not None else jnp.zeros((), jnp.float32)}
    return new_state, metrics


# --------------------------------------------------------------------------------------------
# Data


@dataclasses.dataclass(frozen=True)
class RandomPaddedWindow:
    """A window of uniform length in [min_window, max_window] (cut to the clip), starting at the
    clip's first row with probability `start_probability`, else at a uniform start; zero-padded
    to max_window rows with a boolean mask."""

    min_window: int
    max_window: int
    start_probability: float = 0.0

    def __call__(self, element: dict, rng_: np.random.Generator) -> dict:
        feats = element["features"]
        n = feats.shape[0]
        length = min(n, int(rng_.integers(self.min_window, self.max_window + 1)))
        at_start = self.start_probability > 0 and rng_.random() < self.start_probability
        start = 0 if at_start else int(rng_.integers(0, n - length + 1))
        out = np.zeros((self.max_window, feats.shape[1]), np.float32)
        out[:length] = feats[start : start + length]
        mask = np.arange(self.max_window) < length
        return {"features": out, "mask": mask}


def window_batches(clips: FeatureClips, cfg: TrajectoryConfig) -> grain.MapDataset:
    """Infinite, reshuffled-per-epoch batches {'features': (B, max_window, 263), 'mask': (B, max_window)}."""
    d = cfg.data
    if not 2 <= d.min_window <= d.max_window:
        raise ConfigError(f"data windows must satisfy 2 <= min_window <= max_window, got {d.min_window}..{d.max_window}")
    return (
        grain.MapDataset.source(clips).seed(cfg.run.seed).shuffle().repeat()
        .random_map(RandomPaddedWindow(d.min_window, d.max_window, d.start_probability))
        .batch(d.batch_size, drop_remainder=True)
    )


def transformed_stats(features: Sequence[np.ndarray], relative_velocity: bool) -> Normalizer:
    """Normaliser of the transformed features (group-averaged std, as HumanML3D's Std.npy)."""
    stack = np.concatenate([np.asarray(f, np.float32) for f in features], axis=0)
    stack = np.asarray(traj.transform_features(jnp.asarray(stack), relative_velocity))
    mean, std = group_averaged_stats(stack)
    return Normalizer.create(mean, std)


@dataclasses.dataclass
class TrainingData:
    clips: FeatureClips
    normalizer: Normalizer
    report: dict


def load_training_data(root: Path, cfg: TrajectoryConfig) -> TrainingData:
    result = layout.load_split(root, cfg.data.split, min_frames=cfg.data.min_clip)
    clips = FeatureClips.from_clips(result.clips, min_frames=max(cfg.data.min_clip, 2))
    if len(clips) == 0:
        raise DataError(f"{root} [{cfg.data.split}]: no clip with at least {cfg.data.min_clip} rows ({result.summary()})")
    norm = transformed_stats(clips.features, cfg.model.relative_velocity)
    return TrainingData(clips, norm, {"clips": len(clips), "rows": int(sum(f.shape[0] for f in clips.features)),
                                      "summary": result.summary()})


# --------------------------------------------------------------------------------------------
# Checkpoints and the trained model


def _checkpoint_tree(state: TrainState, normalizer: Normalizer) -> dict:
    return {"train_state": state, "normalizer": normalizer}


def _abstract_tree(cfg: TrajectoryConfig, mesh) -> dict:
    model = build_model(cfg.model)
    tx = make_optimizer(cfg.optim, cfg.run.steps)
    shapes = jax.eval_shape(lambda: _checkpoint_tree(init_state(model, tx, cfg.run.seed, 8), Normalizer.identity(FEATURE_DIM)))
    return checkpointing.abstract_like(shapes, sharding.replicated(mesh))



class TrajectoryModel:
    """A trained trajectory model: module, params, normaliser and config, with batched, bucketed
    (no recompile per length) root prediction."""

    def __init__(self, model: traj.TrajectoryTransformer, params, normalizer: Normalizer, config: TrajectoryConfig):
        self.model = model
        self.params = params
        self.normalizer = normalizer
        self.config = config

    def predict_root_padded(self, body: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Already padded (B, T, 259) body and (B, T) mask -> root rows (B, T, 4), one jitted call."""
        out = traj.predict_root(self.params, jnp.asarray(body, jnp.float32), jnp.asarray(mask, bool), model=self.model,
                                normalizer=self.normalizer, relative_velocity=self.config.model.relative_velocity,
                                dropped=tuple(self.config.model.dropped_inputs))
        return np.asarray(out)

    def predict_root(self, body: np.ndarray, mask: np.ndarray | None = None, *, batch_size: int = 32,
                     bucket: int = 64) -> np.ndarray:
        """Unnormalised body (B, T, 259) -> root rows (B, T, 4); rows outside `mask` are 0.

        Time is padded to a multiple of `bucket`, the batch to a power of two (at most
        `batch_size`; larger batches go in chunks), so repeated calls reuse a few compiled shapes.
        """
        body = np.asarray(body, np.float32)
        b, t = body.shape[:2]
        mask = np.ones((b, t), bool) if mask is None else np.asarray(mask, bool)
        t_pad = bucket_length(max(t, 1), bucket)
        out = np.zeros((b, t, traj.ROOT_DIM), np.float32)
        for start in range(0, b, batch_size):
            n = min(batch_size, b - start)
            rows = min(batch_size, 1 << (n - 1).bit_length())
            pb = np.zeros((rows, t_pad, traj.BODY_DIM), np.float32)
            pm = np.zeros((rows, t_pad), bool)
            pb[:n, :t] = body[start : start + n]
            pm[:n, :t] = mask[start : start + n]
            out[start : start + n] = self.predict_root_padded(pb, pm)[:n, :t]
        return out


def load_trajectory_model(workdir: str | Path, step: int | None = None) -> TrajectoryModel:
    """The model of a training workdir (latest checkpoint by default)."""
    ckpt_dir = Path(workdir) / CHECKPOINTS
    if not ckpt_dir.is_dir():
        raise DataError(f"{workdir}: no trajectory checkpoints (expected {ckpt_dir}); train with 'bmocap trajectory train'")
    with checkpointing.Checkpointer(ckpt_dir) as ckpt:
        if ckpt.latest_step() is None:
            raise DataError(f"{ckpt_dir}: no checkpoint saved yet")
        cfg = config_from_dict(ckpt.read_config(step))
        tree, _, _ = ckpt.restore(_abstract_tree(cfg, sharding.make_mesh(1)), step)
    return TrajectoryModel(build_model(cfg.model), tree["train_state"].params, tree["normalizer"], cfg)


_LOADED: dict[tuple[str, int], TrajectoryModel] = {}


def _cached_model(workdir: str | Path) -> TrajectoryModel:
    """Load once per (workdir, latest step): the synthesis pipeline calls recover repeatedly."""
    path = Path(workdir).absolute()
    with checkpointing.Checkpointer(path / CHECKPOINTS) as ckpt:
        step = ckpt.latest_step()
    if step is None:
        raise DataError(f"{workdir}: no trajectory checkpoints; train with 'bmocap trajectory train'")
    key = (str(path), int(step))
    if key not in _LOADED:
        _LOADED[key] = load_trajectory_model(path, step)
    return _LOADED[key]


def recover_trajectory(
    model_dir: str | Path | TrajectoryModel,
    features: np.ndarray,
    mask: np.ndarray | None = None,
    *,
    replace: Sequence[str] = traj.ROOT_GROUPS,
    batch_size: int = 32,
    bucket: int = 64,
) -> np.ndarray:
    """Body features (B, T, 259) or full features (B, T, 263), unnormalised -> features (B, T, 263)
    with the predicted root features in [0:4] and the body [4:263] unchanged.

    `mask` (B, T) marks valid rows (all valid by default); root rows outside it are 0. With full
    features, `replace` may name a subset of the root groups (root_rot_velocity,
    root_linear_velocity, root_height) to predict; the others are kept from the input. Batched
    and bucketed (see `TrajectoryModel.predict_root`), so new lengths do not recompile.
    """
    tm = model_dir if isinstance(model_dir, TrajectoryModel) else _cached_model(model_dir)
    x = np.asarray(features, np.float32)
    if x.ndim != 3 or x.shape[-1] not in (traj.BODY_DIM, FEATURE_DIM):
        raise DataError(f"features: shape {x.shape}, expected (B, T, {traj.BODY_DIM}) or (B, T, {FEATURE_DIM})")
    if mask is not None and np.shape(mask) != x.shape[:2]:
        raise DataError(f"mask: shape {np.shape(mask)}, expected {x.shape[:2]}")
    body = x if x.shape[-1] == traj.BODY_DIM else x[..., LAYOUT.body]
    sel = traj.root_dims(replace)
    if not sel.all() and x.shape[-1] != FEATURE_DIM:
        raise DataError(f"replace={tuple(replace)} keeps some root features: pass full (B, T, {FEATURE_DIM}) features")
    root = tm.predict_root(body, mask, batch_size=batch_size, bucket=bucket)
    if not sel.all():
        valid = np.ones(x.shape[:2], bool) if mask is None else np.asarray(mask, bool)
        kept = np.where(valid[..., None], x[..., LAYOUT.root], 0.0)
        root = np.where(sel, root, kept)
    return np.concatenate([root, body], axis=-1).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Training



def _step_key(cfg: TrajectoryConfig) -> dict:
    """The config fields the compiled step depends on."""
    d = config_base.to_dict(cfg)
    return {"model": d["model"], "loss": d["loss"], "optim": d["optim"], "steps": cfg.run.steps, "seed": cfg.run.seed}


@lru_cache(maxsize=4)
def _jitted_step(key: str, n_dev: int):
    """The jitted, sharded train step for a config (cached: resuming in one process, as the tests
    do, compiles once)."""
    fields = json.loads(key)
    cfg = config_from_dict({"model": fields["model"], "loss": fields["loss"], "optim": fields["optim"],
                            "run": {"steps": fields["steps"], "seed": fields["seed"]}})
    mesh = sharding.make_mesh(n_dev)
    repl, batch_sh = sharding.replicated(mesh), sharding.batch_sharded(mesh)
    return jax.jit(
        partial(train_step, model=build_model(cfg.model), tx=make_optimizer(cfg.optim, cfg.run.steps), loss=cfg.loss,
                seed=cfg.run.seed, schedule=learning_rate_schedule(cfg.optim, cfg.run.steps),
                relative_velocity=cfg.model.relative_velocity, dropped=tuple(cfg.model.dropped_inputs)),
        in_shardings=(repl, batch_sh, repl), out_shardings=(repl, repl), donate_argnums=0,
    )


def train(
    cfg: TrajectoryConfig,
    workdir: str | Path,
    data_root: str | Path,
    *,
    progress: bool = True,
    max_steps: int | None = None,
) -> dict:
    """Train (or resume, when WORKDIR has checkpoints) a trajectory model; returns run facts.

    `max_steps` stops early (the schedule still follows cfg.run.steps) - used to test resuming.
    """
    check_model_config(cfg.model)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    data = load_training_data(Path(data_root), cfg)
    n_dev = cfg.run.devices or jax.device_count()
    if cfg.data.batch_size % n_dev:
        raise ConfigError(f"data.batch_size {cfg.data.batch_size} is not divisible by {n_dev} devices")
    mesh = sharding.make_mesh(n_dev)
    repl = sharding.replicated(mesh)
    model = build_model(cfg.model)
    tx = make_optimizer(cfg.optim, cfg.run.steps)

    ckpt = checkpointing.Checkpointer(workdir / CHECKPOINTS, max_to_keep=2)
    iterator = iter(window_batches(data.clips, cfg).to_iter_dataset())
    start = ckpt.latest_step()
    if start is not None:
        config_base.check_same_model(ckpt.read_config(start), cfg, str(workdir))
        tree, data_state, _ = ckpt.restore(_abstract_tree(cfg, mesh), start)
        state, normalizer = tree["train_state"], tree["normalizer"]
        if normalizer.fingerprint() != data.normalizer.fingerprint():
            raise ConfigError(f"{workdir}: the training data's statistics differ from those the run started with")
        iterator.set_state(data_state)
        resumed_from = f"{workdir} step {start}"
    else:
        state = init_state(model, tx, cfg.run.seed, cfg.data.max_window)
        normalizer, resumed_from, start = data.normalizer, None, 0
    state = jax.device_put(state, repl)
    normalizer = jax.device_put(normalizer, repl)
    config_dict = config_base.to_dict(cfg)
    write_run_metadata(workdir, {"trajectory": config_dict, "data": str(data_root)}, cfg.run.seed)
    truncate_jsonl(workdir / LOG, start)

    step_fn = _jitted_step(json.dumps(_step_key(cfg), sort_keys=True), n_dev)
    end = cfg.run.steps if max_steps is None else min(cfg.run.steps, max_steps)
    state, last = loop.run_steps(
        step_fn, state, iterator, mesh, start=start, end=end, batch_keys=("features", "mask"),
        log_path=workdir / LOG, log_every=cfg.run.log_every, checkpoint_every=cfg.run.checkpoint_every,
        save=lambda done, st, data_state: ckpt.save(done, _checkpoint_tree(st, normalizer), data_state, config_dict),
        postfix=lambda m: {"loss": f"{m['loss']:.4f}", "traj": f"{m['trajectory_loss_m']:.3f}m"},
        desc="trajectory", progress=progress, step_args=(normalizer,),
    )
    ckpt.close()
    return {"workdir": str(workdir), "steps": end, "resumed_from": resumed_from, "last": last, "data": data.report}


# --------------------------------------------------------------------------------------------
# Evaluation


@jax.jit
def _errors(pred_root: Array, true_features: Array, mask: Array) -> dict:
    pred = traj.assemble_features(pred_root, true_features[..., LAYOUT.body])
    return traj.trajectory_errors(pred, true_features, mask)


def _pool(sums: dict[str, float], count: dict[str, float], clips: int) -> dict:
    frames = count["frames"]
    return {
        "position_error_m": sums["position_m"] / frames,
        "planar_error_m": sums["planar_m"] / frames,
        "heading_error_deg": sums["heading_deg"] / frames,
        "height_error_m": sums["height_m"] / frames,
        "final_planar_error_m": sums["final_planar_m"] / max(clips, 1),
    }


PIN_MODES = ("xz", "xyz")


def pinned_root_features(joints: np.ndarray, features: np.ndarray, pin: str = "xz", bucket: int = 64) -> np.ndarray:
    """Re-encode a clip with its pelvis held at its frame-0 position: the input a pelvis-centred
    (synthetic) motion gives. `pin` 'xz' holds the ground-plane position, 'xyz' the height too.

    The clip's dropped last frame is rebuilt first (`restore_dropped_frame`), so the result has
    as many rows as `features`; frame 0 is unchanged, so the canonical frame is the same.
    """
    if pin not in PIN_MODES:
        raise ConfigError(f"pin_root must be one of {PIN_MODES}, got {pin!r}")
    full = np.asarray(codec.restore_dropped_frame(jnp.asarray(joints), jnp.asarray(features)))
    axes = np.array([1.0, 0.0, 1.0] if pin == "xz" else [1.0, 1.0, 1.0], np.float32)
    pinned = full - (full[:, :1] - full[:1, :1]) * axes
    n = pinned.shape[0]
    padded = np.concatenate([pinned, np.repeat(pinned[-1:], bucket_length(n, bucket) + 1 - n, axis=0)])
    return np.asarray(codec.encode(padded, length=n))[: n - 1]


def evaluate(tm: TrajectoryModel, root: str | Path, split: str = "test", batch_size: int = 16,
             clips: list | None = None, bucket: int = 64, pin_root: str | None = None,
             replace: Sequence[str] = traj.ROOT_GROUPS) -> dict:
    """Whole-clip root-trajectory errors of the model and the zero-velocity baselines.

    Errors are means over every valid frame of all clips (pooled), positions integrated from
    frame 0; final_planar_error_m is the mean over clips of the XZ error at the last frame.
    Also reported: the yaw-rate error of row 0 (the reference encoding's heading jump) and of
    the other integrated rows, in degrees of full yaw. With `pin_root` ('xz' or 'xyz') the model
    reads the body features of each clip re-encoded with its pelvis held still
    (`pinned_root_features`) and is scored against the original clip's trajectory. `replace`
    names the root groups the model predicts; the others come from the model's input features
    (as `recover_trajectory(..., replace=...)` keeps them), e.g. the codec's own yaw rate.
    """
    sel = traj.root_dims(replace)
    if clips is None:
        result = layout.load_split(root, split, min_frames=2, joints=pin_root is not None)
        clips, problems = result.clips, len(result.problems)
    else:
        problems = 0
    if not clips:
        raise DataError(f"{root} [{split}]: no clip to evaluate")
    groups = layout.read_groups(root)
    height = float(tm.normalizer.mean[LAYOUT.root_height.start])
    names = ("model", "zero_velocity", "zero_velocity_clip_height")
    sums = {n: {} for n in names}
    by_group: dict[str, dict[str, list[float]]] = {}
    frames = 0.0
    true_path = 0.0
    yaw0, yaw_rest, rest_rows = 0.0, 0.0, 0.0
    feats = [np.asarray(c.features, np.float32) for c in clips]
    if pin_root is not None:
        if any(c.joints is None for c in clips):
            raise DataError(f"{root} [{split}]: pin_root needs the clips' new_joints files")
        inputs = [pinned_root_features(c.joints, f, pin_root) for c, f in zip(clips, feats)]
    else:
        inputs = feats
    for start in range(0, len(feats), batch_size):
        chunk = feats[start : start + batch_size]
        idx = list(range(start, start + len(chunk)))
        length = bucket_length(max(f.shape[0] for f in chunk), bucket)
        padded, mask = pad_clips(chunk, length=length)
        inp, _ = pad_clips(inputs[start : start + batch_size], length=length)
        if len(chunk) < batch_size:  # fixed batch shape: one compile per length bucket
            extra = batch_size - len(chunk)
            padded = np.concatenate([padded, np.zeros((extra,) + padded.shape[1:], np.float32)])
            inp = np.concatenate([inp, np.zeros((extra,) + inp.shape[1:], np.float32)])
            mask = np.concatenate([mask, np.zeros((extra, length), bool)])
        pred = tm.predict_root_padded(inp[..., LAYOUT.body], mask)
        pred = np.where(sel, pred, inp[..., LAYOUT.root])
        lengths = mask.sum(axis=1)
        clip_h = (padded[..., LAYOUT.root_height.start] * mask).sum(1) / np.maximum(lengths, 1)
        roots = {
            "model": pred,
            "zero_velocity": np.asarray(traj.zero_velocity_root(mask.shape, height)),
            "zero_velocity_clip_height": np.asarray(traj.zero_velocity_root(mask.shape, jnp.asarray(clip_h)[:, None])),
        }
        for name, r in roots.items():
            r = np.where(mask[..., None], r, 0.0)
            err = {k: np.asarray(v) for k, v in _errors(jnp.asarray(r), jnp.asarray(padded), jnp.asarray(mask)).items()}
            for k, v in err.items():
                sums[name][k] = sums[name].get(k, 0.0) + float(v[: len(chunk)].sum())
            for b, i in enumerate(idx):
                g = groups.get(clips[i].id)
                if g is not None:
                    entry = by_group.setdefault(g, {})
                    entry.setdefault(name, [0.0, 0.0])
                    entry[name][0] += float(err["planar_m"][b])
                    entry[name][1] += float(err["frames"][b])
            if name == "model":
                frames += float(err["frames"][: len(chunk)].sum())
                true_path += float(err["true_path_m"][: len(chunk)].sum())
        yaw_err = np.degrees(2 * np.abs(pred[..., 0] - padded[..., 0]))
        yaw0 += float(yaw_err[: len(chunk), 0].sum())
        rest = (np.arange(length)[None] >= 1) & (np.arange(length)[None] < (lengths[:, None] - 1))
        yaw_rest += float((yaw_err * rest)[: len(chunk)].sum())
        rest_rows += float(rest[: len(chunk)].sum())
    n = len(clips)
    out = {name: _pool(sums[name], {"frames": frames}, n) for name in names}
    out["model"]["yaw_rate_error_row0_deg"] = yaw0 / n
    out["model"]["yaw_rate_error_other_rows_deg"] = yaw_rest / max(rest_rows, 1.0)
    out["planar_error_m_by_group"] = {
        g: {name: v[0] / max(v[1], 1.0) for name, v in entry.items()} for g, entry in sorted(by_group.items())
    }
    out.update({"clips": n, "frames": int(frames), "skipped": problems, "split": split, "pin_root": pin_root,
                "replace": list(replace),
                "mean_true_path_m": true_path / n, "baseline_height_m": height})
    return out


def markdown_table(result: dict) -> str:
    """Model vs zero-velocity baselines (errors against the ground truth)."""
    rows = [("model", "model"), ("zero-velocity (training-mean height)", "zero_velocity"),
            ("zero-velocity (clip-mean height, oracle)", "zero_velocity_clip_height")]
    pinned = f", inputs re-encoded with the pelvis pinned ({result['pin_root']})" if result.get("pin_root") else ""
    if list(result.get("replace", traj.ROOT_GROUPS)) != list(traj.ROOT_GROUPS):
        pinned += f", model predicts only {', '.join(result['replace'])}"
    lines = [(f"{result['split']}: {result['clips']} clips, {result['frames']} frames{pinned}, "
              f"mean ground-truth path {result['mean_true_path_m']:.2f} m"),
             "",
             "| predictor | root position (m) | planar (m) | final planar (m) | heading (deg) | height (m) |",
             "|---|---:|---:|---:|---:|---:|"]
    for label, key in rows:
        r = result[key]
        lines.append(f"| {label} | {r['position_error_m']:.3f} | {r['planar_error_m']:.3f} | {r['final_planar_error_m']:.3f} | "
                     f"{r['heading_error_deg']:.2f} | {r['height_error_m']:.4f} |")
    m = result["model"]
    lines += ["", (f"model yaw-rate error: row 0 {m['yaw_rate_error_row0_deg']:.2f} deg, "
                   f"other rows {m['yaw_rate_error_other_rows_deg']:.3f} deg")]
    if result.get("planar_error_m_by_group"):
        lines += ["", "| group | model planar (m) | zero-velocity planar (m) |", "|---|---:|---:|"]
        for g, v in result["planar_error_m_by_group"].items():
            lines.append(f"| {g} | {v['model']:.3f} | {v['zero_velocity']:.3f} |")
    return "\n".join(lines)
