"""Trajectory stage: train (or resume) the root-trajectory model in a workdir, load it, and
evaluate it on whole clips against the zero-velocity baselines (docs/trajectory.md)."""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Sequence
from functools import lru_cache, partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax import fileio
from bmocap_jax.configs import base as config_base
from bmocap_jax.configs.trajectory import TrajectoryConfig, config_from_dict
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import pipelines
from bmocap_jax.data.sources import FeatureClips, bucket_length, pad_clips
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.features.humanml3d import FEATURE_DIM, LAYOUT
from bmocap_jax.features.normalization import Normalizer, group_averaged_stats
from bmocap_jax.infra import checkpointing, distributed, loop, sharding
from bmocap_jax.infra.logging import run_metadata, truncate_jsonl
from bmocap_jax.infra.state import TrainState
from bmocap_jax.synthesis import trajectory as traj
from bmocap_jax.synthesis import trajectory_steps as steps
from bmocap_jax.synthesis.trajectory import TrajectoryModel

Array = jax.Array
CHECKPOINTS = "checkpoints"
LOG = "log.jsonl"
EMBEDDED_DIR = "toy_data"  # where `train` writes the embedded dataset when no data is given
EMBEDDED_CLIPS = 280


# --------------------------------------------------------------------------------------------
# Data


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


def load_training_data(root: Path, cfg: TrajectoryConfig, strict: bool = False) -> TrainingData:
    """The split's clips of at least data.min_clip rows; `report['clips']` is the
    `pipelines.clip_report` of the clips skipped and why (`strict`: any of them is an error)."""
    min_frames = max(cfg.data.min_clip, 2)
    result = layout.load_split(root, cfg.data.split, min_frames=min_frames)
    clips_report = pipelines.clip_report(result, root, cfg.data.split, strict=strict)
    clips = FeatureClips.from_clips(result.clips, min_frames=min_frames)
    if len(clips) == 0:
        raise DataError(
            f"{root} [{cfg.data.split}]: no clip with at least {cfg.data.min_clip} rows "
            f"({result.summary()})"
        )
    norm = transformed_stats(clips.features, cfg.model.relative_velocity)
    return TrainingData(
        clips,
        norm,
        {
            "clips": len(clips),
            "rows": int(sum(f.shape[0] for f in clips.features)),
            "summary": result.summary(),
            "clips_report": clips_report,
        },
    )


# --------------------------------------------------------------------------------------------
# Checkpoints and the trained model


def _checkpoint_tree(state: TrainState, normalizer: Normalizer) -> dict:
    return {"train_state": state, "normalizer": normalizer}


@lru_cache(maxsize=4)
def _optimizer(optim_cfg, total_steps: int):
    """One optimiser object per config: init_state's compiled program is cached on it."""
    return steps.make_optimizer(optim_cfg, total_steps)


def _abstract_tree(cfg: TrajectoryConfig, mesh) -> dict:
    model = traj.build_model(cfg.model)
    tx = _optimizer(cfg.optim, cfg.run.steps)
    shapes = jax.eval_shape(
        lambda: _checkpoint_tree(
            steps.init_state(model, tx, cfg.run.seed, 8), Normalizer.identity(FEATURE_DIM)
        )
    )
    return checkpointing.abstract_like(shapes, sharding.replicated(mesh))


def load_trajectory_model(workdir: str | Path, step: int | None = None) -> TrajectoryModel:
    """The model of a training workdir (latest checkpoint by default)."""
    trained = checkpointing.open_trained(
        workdir, "trajectory", "bmocap trajectory train", CHECKPOINTS
    )
    with trained as ckpt:
        cfg = config_from_dict(ckpt.read_config(step))
        tree, _, _ = ckpt.restore(_abstract_tree(cfg, sharding.make_mesh(1)), step)
    return TrajectoryModel(
        traj.build_model(cfg.model), tree["train_state"].params, tree["normalizer"], cfg
    )


# --------------------------------------------------------------------------------------------
# Training


@lru_cache(maxsize=4)
def _jitted_step(model_cfg, loss_cfg, optim_cfg, total_steps: int, seed: int, n_dev: int):
    """The jitted, sharded train step, cached on the frozen configs it depends on (resuming in
    one process, as the tests do, compiles once)."""
    step = partial(
        steps.train_step,
        model=traj.build_model(model_cfg),
        tx=_optimizer(optim_cfg, total_steps),
        loss=loss_cfg,
        seed=seed,
        schedule=steps.learning_rate_schedule(optim_cfg, total_steps),
        relative_velocity=model_cfg.relative_velocity,
        dropped=tuple(model_cfg.dropped_inputs),
    )
    return sharding.jit_train_step(step, sharding.make_mesh(n_dev), replicated_args=1)  # normalizer


def train(
    cfg: TrajectoryConfig,
    workdir: str | Path,
    data_root: str | Path,
    *,
    progress: bool = True,
    max_steps: int | None = None,
    strict: bool = False,
) -> dict:
    """Train (or resume, when WORKDIR has checkpoints) a trajectory model; returns run facts.

    Clips the split lists but training cannot use are printed (a count, on stderr) and listed
    under `clips` in WORKDIR/run.json (the result's `data['clips_report']`, its count
    `skipped`); with `strict` they are an error.
    `max_steps` stops early (the schedule still follows cfg.run.steps) - used to test resuming.
    """
    steps.check_model_config(cfg.model)
    workdir = Path(workdir)
    loop.check_steps(cfg.run.steps, None, workdir)
    data = load_training_data(Path(data_root), cfg, strict)
    report = data.report["clips_report"]
    message = pipelines.skip_message(report, str(workdir / "run.json"))
    if message:
        print(f"trajectory data: {message}", file=sys.stderr)
    workdir.mkdir(parents=True, exist_ok=True)
    mesh = sharding.training_mesh(cfg.run.devices, cfg.data.batch_size)
    n_dev = mesh.size
    repl = sharding.replicated(mesh)
    model = traj.build_model(cfg.model)
    tx = _optimizer(cfg.optim, cfg.run.steps)

    ckpt = checkpointing.Checkpointer(workdir / CHECKPOINTS, max_to_keep=2)
    iterator = pipelines.iterate(
        pipelines.padded_window_batches(
            data.clips,
            min_window=cfg.data.min_window,
            max_window=cfg.data.max_window,
            batch_size=cfg.data.batch_size,
            seed=cfg.run.seed,
            start_probability=cfg.data.start_probability,
            process=distributed.process_slot(),
        )
    )
    start = ckpt.latest_step()
    if start is not None:
        loop.check_steps(cfg.run.steps, start, workdir)
        config_base.check_same_model(ckpt.read_config(start), cfg, str(workdir))
        tree, data_state, _ = ckpt.restore(_abstract_tree(cfg, mesh), start)
        state, normalizer = tree["train_state"], tree["normalizer"]
        if normalizer.fingerprint() != data.normalizer.fingerprint():
            raise ConfigError(
                f"{workdir}: the training data's statistics differ from those the run started with"
            )
        iterator.set_state(data_state)
        resumed_from = f"{workdir} step {start}"
    else:
        state = steps.init_state(model, tx, cfg.run.seed, cfg.data.max_window)
        normalizer, resumed_from, start = data.normalizer, None, 0
    state = jax.device_put(state, repl)
    normalizer = jax.device_put(normalizer, repl)
    config_dict = config_base.to_dict(cfg)
    run = run_metadata({"trajectory": config_dict, "data": str(data_root)}, cfg.run.seed)
    if distributed.is_primary():
        fileio.write_json(workdir / "run.json", {**run, "clips": {"data": report}})
        truncate_jsonl(workdir / LOG, start)

    step_fn = _jitted_step(cfg.model, cfg.loss, cfg.optim, cfg.run.steps, cfg.run.seed, n_dev)
    end = cfg.run.steps if max_steps is None else min(cfg.run.steps, max_steps)
    state, last = loop.run_steps(
        step_fn,
        state,
        iterator,
        mesh,
        start=start,
        end=end,
        batch_keys=("features", "mask"),
        log_path=workdir / LOG,
        log_every=cfg.run.log_every,
        checkpoint_every=cfg.run.checkpoint_every,
        save=lambda done, st, data_state: ckpt.save(
            done, _checkpoint_tree(st, normalizer), data_state, config_dict
        ),
        postfix=lambda m: {"loss": f"{m['loss']:.4f}", "traj": f"{m['trajectory_loss_m']:.3f}m"},
        desc="trajectory",
        progress=progress,
        step_args=(normalizer,),
    )
    ckpt.close()
    return {
        "workdir": str(workdir),
        "steps": end,
        "resumed_from": resumed_from,
        "last": last,
        "data": data.report,
        "skipped": len(report["skipped"]),
    }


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


def pinned_root_features(
    joints: np.ndarray, features: np.ndarray, pin: str = "xz", bucket: int = 64
) -> np.ndarray:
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
    padded = np.concatenate(
        [pinned, np.repeat(pinned[-1:], bucket_length(n, bucket) + 1 - n, axis=0)]
    )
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
            "zero_velocity_clip_height": np.asarray(
                traj.zero_velocity_root(mask.shape, jnp.asarray(clip_h)[:, None])
            ),
        }
        for name, r in roots.items():
            r = np.where(mask[..., None], r, 0.0)
            err = {
                k: np.asarray(v)
                for k, v in _errors(jnp.asarray(r), jnp.asarray(padded), jnp.asarray(mask)).items()
            }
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
        g: {name: v[0] / max(v[1], 1.0) for name, v in entry.items()}
        for g, entry in sorted(by_group.items())
    }
    out.update(
        {
            "clips": n,
            "frames": int(frames),
            "skipped": problems,
            "split": split,
            "pin_root": pin_root,
            "replace": list(replace),
            "mean_true_path_m": true_path / n,
            "baseline_height_m": height,
        }
    )
    return out


def markdown_table(result: dict) -> str:
    """Model vs zero-velocity baselines (errors against the ground truth)."""
    rows = [("model", "model"), ("zero-velocity (training-mean height)", "zero_velocity"),
            ("zero-velocity (clip-mean height, oracle)", "zero_velocity_clip_height")]
    pinned = (
        f", inputs re-encoded with the pelvis pinned ({result['pin_root']})"
        if result.get("pin_root")
        else ""
    )
    if list(result.get("replace", traj.ROOT_GROUPS)) != list(traj.ROOT_GROUPS):
        pinned += f", model predicts only {', '.join(result['replace'])}"
    lines = [
        (
            f"{result['split']}: {result['clips']} clips, {result['frames']} frames{pinned}, "
            f"mean ground-truth path {result['mean_true_path_m']:.2f} m"
        ),
        "",
        "| predictor | root position (m) | planar (m) | final planar (m) | heading (deg) | "
        "height (m) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for label, key in rows:
        r = result[key]
        lines.append(
            f"| {label} | {r['position_error_m']:.3f} | {r['planar_error_m']:.3f} | "
            f"{r['final_planar_error_m']:.3f} | "
            f"{r['heading_error_deg']:.2f} | {r['height_error_m']:.4f} |"
        )
    m = result["model"]
    lines += ["", (f"model yaw-rate error: row 0 {m['yaw_rate_error_row0_deg']:.2f} deg, "
                   f"other rows {m['yaw_rate_error_other_rows_deg']:.3f} deg")]
    if result.get("planar_error_m_by_group"):
        lines += ["", "| group | model planar (m) | zero-velocity planar (m) |", "|---|---:|---:|"]
        for g, v in result["planar_error_m_by_group"].items():
            lines.append(f"| {g} | {v['model']:.3f} | {v['zero_velocity']:.3f} |")
    return "\n".join(lines)


def embedded_data(workdir: Path) -> Path:
    """The embedded dataset under WORKDIR (written on first use): training data when none is
    given."""
    from bmocap_jax.data import toy

    root = workdir / EMBEDDED_DIR
    if not (root / "toy.json").is_file():
        print(f"no --data given: writing the embedded dataset ({EMBEDDED_CLIPS} clips) to {root}")
        toy.write_toy_dataset(root, clips=EMBEDDED_CLIPS, seed=0)
    return root


def training_data_of(workdir: Path) -> Path:
    """The dataset a workdir was trained on (from its run.json)."""
    run = workdir / "run.json"
    if not run.is_file():
        raise DataError(f"{workdir}: no run.json; pass --data")
    return Path(json.loads(run.read_text())["config"]["data"])


def recover_file(tm: TrajectoryModel, features: Path, out: Path) -> dict:
    """Root features predicted for a (T, 259|263) or (N, T, 259|263) feature file."""
    arr = layout.load_npy(features)
    if arr.ndim not in (2, 3) or arr.shape[-1] not in (259, 263):
        raise DataError(f"{features}: shape {arr.shape}, expected (T, 259|263) or (N, T, 259|263)")
    single = arr.ndim == 2
    rec = traj.recover_trajectory(tm, arr[None] if single else arr)
    rec = rec[0] if single else rec
    fileio.save_npy(out, rec)
    return {"shape": rec.shape}
