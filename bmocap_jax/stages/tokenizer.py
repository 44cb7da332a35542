"""Tokenizer stage: train (or resume) a VQ-VAE in a workdir, load it, evaluate it, tokenize a
dataset. The workdir layout and the resume order are in docs/tokenizer.md."""

from __future__ import annotations

import dataclasses
import sys
from functools import lru_cache
from pathlib import Path

import jax
import numpy as np

from bmocap_jax import fileio, rng
from bmocap_jax.configs import base as config_base
from bmocap_jax.configs.tokenizer import DataConfig, TokenizerConfig, config_from_dict
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import pipelines
from bmocap_jax.data.sources import FeatureClips
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.features.humanml3d import LAYOUT
from bmocap_jax.features.normalization import Normalizer
from bmocap_jax.infra import checkpointing, distributed, loop, sharding
from bmocap_jax.infra.logging import run_metadata, truncate_jsonl
from bmocap_jax.infra.state import TrainState
from bmocap_jax.tokenizer import steps
from bmocap_jax.tokenizer.inference import Tokenizer

CHECKPOINTS = "checkpoints"
LOG = "log.jsonl"


@dataclasses.dataclass
class TrainingData:
    real: FeatureClips
    synthetic: FeatureClips | None
    normalizer: Normalizer
    report: dict
    normalization: dict  # where the statistics came from (normalizer_for)


def normalizer_for(root: Path, data: DataConfig) -> tuple[Normalizer, dict]:
    """The statistics a run normalises with, and a record of where they came from (run.json)."""
    if data.normalization == "evaluator" and data.meta:
        from bmocap_jax.interop.t2mgpt import normalizer_from_meta

        norm = normalizer_from_meta(Path(data.meta), LAYOUT.dim)
        record = {"mode": "evaluator", "source": "meta files", "path": str(data.meta)}
    elif data.normalization == "evaluator":
        mean, std = layout.load_mean_std(root)
        norm = Normalizer.evaluator_scaled(mean, std, data.feat_bias)
        record = {
            "mode": "evaluator",
            "source": f"derived: {root}/Mean.npy, Std.npy with the std of the root [0:4] and "
            f"foot contacts [259:263] divided by {data.feat_bias:g}",
            "path": str(root),
            "feat_bias": data.feat_bias,
        }
    elif data.normalization == "dataset":
        if data.meta:
            raise ConfigError(
                f"data.meta={data.meta!r} is only read with data.normalization=evaluator "
                "(T2M-GPT's statistics); this run asks for the dataset's Mean/Std"
            )
        norm = Normalizer.create(*layout.load_mean_std(root))
        record = {"mode": "dataset", "source": f"{root}/Mean.npy, Std.npy", "path": str(root)}
    else:
        raise ConfigError(
            f"data.normalization must be 'dataset' or 'evaluator', got {data.normalization!r}"
        )
    return norm, {**record, "fingerprint": norm.fingerprint()}


def load_training_data(
    real_root: Path, synthetic_root: Path | None, cfg: TokenizerConfig, strict: bool = False
) -> TrainingData:
    """Clips long enough for a window from the real split and (optionally) the synthetic folder.

    `report` holds a `pipelines.clip_report` per source ('real', 'synthetic'): every clip the
    split lists but training cannot use, with the reason; `strict` makes any such clip an error.
    """
    window = cfg.data.window
    ratio = pipelines.parse_ratio(cfg.data.ratio)
    if synthetic_root is None and ratio[1] > 0:
        raise ConfigError(
            f"ratio {cfg.data.ratio} needs synthetic data: pass --synthetic DIR (or --ratio 1:0)"
        )
    real = layout.load_split(real_root, cfg.data.split, min_frames=window)
    report = {"real": pipelines.clip_report(real, real_root, cfg.data.split, strict=strict)}
    syn_clips = None
    if synthetic_root is not None and ratio[1] > 0:
        split = cfg.data.synthetic_split
        syn = layout.load_split(synthetic_root, split, min_frames=window)
        report["synthetic"] = pipelines.clip_report(syn, synthetic_root, split, strict=strict)
        syn_clips = FeatureClips.from_clips(syn.clips, source=1, min_frames=window)
        if len(syn_clips) == 0:
            raise DataError(
                f"{synthetic_root} [{split}]: no clip with at least {window} frames "
                f"({syn.summary()})"
            )
    real_clips = FeatureClips.from_clips(real.clips, source=0, min_frames=window)
    if len(real_clips) == 0 and ratio[0] > 0:
        raise DataError(
            f"{real_root} [{cfg.data.split}]: no clip with at least {window} frames "
            f"({real.summary()})"
        )
    norm, record = normalizer_for(real_root, cfg.data)
    return TrainingData(real_clips, syn_clips, norm, report, record)


def _batch_iterator(data: TrainingData, cfg: TokenizerConfig):
    ds = pipelines.training_batches(
        data.real,
        data.synthetic,
        ratio=pipelines.parse_ratio(cfg.data.ratio),
        batch_size=cfg.data.batch_size,
        window=cfg.data.window,
        seed=cfg.run.seed,
        mean=np.asarray(data.normalizer.mean),
        std=np.asarray(data.normalizer.std),
        process=distributed.process_slot(),
    )
    return pipelines.iterate(ds)


def _checkpoint_tree(state: TrainState, normalizer: Normalizer) -> dict:
    return {"train_state": state, "normalizer": normalizer}



def _abstract_tree(cfg: TokenizerConfig, mesh) -> dict:
    shapes = jax.eval_shape(
        lambda: _checkpoint_tree(fresh_state(cfg), Normalizer.identity(cfg.model.input_dim))
    )
    return checkpointing.abstract_like(shapes, sharding.replicated(mesh))


def load_tokenizer(workdir: str | Path, step: int | None = None) -> Tokenizer:
    """The tokenizer of a training workdir (latest checkpoint by default)."""
    trained = checkpointing.open_trained(
        workdir, "tokenizer", "bmocap tokenizer train", CHECKPOINTS
    )
    with trained as ckpt:
        cfg = config_from_dict(ckpt.read_config(step))
        tree, _, _ = ckpt.restore(_abstract_tree(cfg, sharding.make_mesh(1)), step)
    state: TrainState = tree["train_state"]
    if not bool(state.collections["codebook"]["quantizer"]["initialized"]):
        raise DataError(
            f"{workdir}: the checkpoint's codebook was never initialised (no training step ran)"
        )
    model = steps.build_model(cfg.model, cfg.quantizer)
    return Tokenizer(model, state.variables(), tree["normalizer"], cfg)


def _init_from(
    path: Path, state: TrainState, cfg: TokenizerConfig
) -> tuple[TrainState, Normalizer | None]:
    """Params and codebook from another workdir, or from T2M-GPT weights (a folder written by
    `bmocap import-t2mgpt`, or the VQ .pth itself): fresh optimiser and step 0. A T2M-GPT codebook
    seeds the EMA state (`interop.t2mgpt.seed_codebook`), so it is not re-initialised."""
    from bmocap_jax.interop import t2mgpt

    pretrained = t2mgpt.is_converted_folder(path) or path.is_file()
    source = t2mgpt.load_vqvae(path) if pretrained else load_tokenizer(path)
    config_base.check_same_model(config_base.to_dict(source.config), cfg, str(path))
    if source.normalizer is None and cfg.data.normalization != "evaluator":
        import warnings

        warnings.warn(
            f"{path}: no normalisation statistics stored with these T2M-GPT weights "
            "(import them with "
            "--meta); they expect T2M-GPT's evaluator-scaled std, and this run normalises with the "
            "dataset's Mean/Std (use --set data.normalization=evaluator)",
            stacklevel=2,
        )
    collections = {"codebook": source.variables["codebook"]}
    return state.replace(
        params=source.variables["params"], collections=collections
    ), source.normalizer


# The optimiser settings read at run time (run_values), not compiled into the step.
_RUN_TIME_OPTIM = {"lr": 0.0, "warmup_steps": 0, "milestone_fractions": (), "milestones": (),
                   "gamma": 1.0}


def run_values(cfg: TokenizerConfig) -> dict:
    """What the jitted step reads at run time: the seed's key and the learning-rate schedule.
    Runs that differ only in seed, steps, lr, warm-up or milestones share one compiled program
    (a seed or lr sweep compiles once)."""
    key = np.asarray(jax.random.key_data(rng.root_key(cfg.run.seed)))  # host data: any mesh
    return {"key": key, "schedule": steps.schedule_values(cfg.optim, cfg.run.steps)}


def jitted_step(cfg: TokenizerConfig, n_dev: int):
    """The jitted, sharded train step `fn(state, batch, run_values(cfg))` for cfg's model."""
    return _jitted_step(cfg.model, cfg.quantizer, cfg.loss, _compiled_optim(cfg), n_dev)


def _compiled_optim(cfg: TokenizerConfig):
    return dataclasses.replace(cfg.optim, **_RUN_TIME_OPTIM)


@lru_cache(maxsize=4)
def _state_optimizer(optim_cfg):
    """The optimiser states are built with (steps.init_state): one object per config, so its
    compiled program is reused. Its schedule never runs: the step reads the rate from
    run_values."""
    return steps.make_optimizer(optim_cfg, 0)


def fresh_state(cfg: TokenizerConfig) -> TrainState:
    """A fresh train state for cfg (params from cfg.run.seed)."""
    model = steps.build_model(cfg.model, cfg.quantizer)
    return steps.init_state(model, _state_optimizer(_compiled_optim(cfg)), cfg.run.seed,
                            cfg.data.window)


def compiled_step(cfg: TokenizerConfig, mesh):
    """`jitted_step` compiled ahead of time for cfg's batch on `mesh` (`loop.compile_ahead`:
    before the train state exists; at paper widths, 32 x 64 on a CPU, peak 1,031 -> 888 MB)."""
    batch = {
        "features": jax.ShapeDtypeStruct(
            (cfg.data.batch_size, cfg.data.window, cfg.model.input_dim), np.float32),
        "source": jax.ShapeDtypeStruct((cfg.data.batch_size,), np.int32),
    }
    run = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype),
                       run_values(cfg))
    return loop.compile_ahead(jitted_step(cfg, mesh.size),
                              jax.eval_shape(lambda: fresh_state(cfg)), batch, run)


@lru_cache(maxsize=4)
def _jitted_step(model_cfg, quantizer_cfg, loss_cfg, optim_cfg, n_dev: int):
    """Cached on the frozen configs the program depends on: training the same model again in
    one process (resume, the demo, sweeps, other seeds or step counts) traces once."""
    model = steps.build_model(model_cfg, quantizer_cfg)

    def step(state: TrainState, batch: dict, run: dict):
        schedule = steps.schedule_from(run["schedule"])
        tx = steps.make_optimizer(optim_cfg, 0, schedule)
        return steps.train_step(state, batch, model=model, tx=tx, loss=loss_cfg,
                                seed=jax.random.wrap_key_data(run["key"]), schedule=schedule)

    return sharding.jit_train_step(step, sharding.make_mesh(n_dev), replicated_args=1)


def train(
    cfg: TokenizerConfig,
    workdir: str | Path,
    real_root: str | Path,
    synthetic_root: str | Path | None = None,
    *,
    init_from: str | Path | None = None,
    progress: bool = True,
    max_steps: int | None = None,
    strict: bool = False,
) -> dict:
    """Train (or resume) a tokenizer; returns the last logged metrics and run facts.

    Clips the splits list but training cannot use are printed (a count, on stderr) and listed
    under `clips` in WORKDIR/run.json (the result's `data`, its count `skipped`); with `strict`
    they are an error.
    `max_steps` stops early (the schedule still follows cfg.run.steps) - used to test resuming.
    """
    workdir = Path(workdir)
    loop.check_steps(cfg.run.steps, None, workdir)
    data = load_training_data(
        Path(real_root), None if synthetic_root is None else Path(synthetic_root), cfg, strict
    )
    for report in data.report.values():
        message = pipelines.skip_message(report, str(workdir / "run.json"))
        if message:
            print(f"tokenizer data: {message}", file=sys.stderr)
    workdir.mkdir(parents=True, exist_ok=True)
    mesh = sharding.training_mesh(cfg.run.devices, cfg.data.batch_size)
    repl = sharding.replicated(mesh)
    step_fn = compiled_step(cfg, mesh)  # before the state exists (compiled_step says why)

    ckpt = checkpointing.Checkpointer(workdir / CHECKPOINTS, max_to_keep=2)
    start = ckpt.latest_step()
    data_state = None
    if start is not None:
        loop.check_steps(cfg.run.steps, start, workdir)
        saved = ckpt.read_config(start)
        config_base.check_same_model(saved, cfg, str(workdir))
        tree, data_state, _ = ckpt.restore(_abstract_tree(cfg, mesh), start)
        state, normalizer = tree["train_state"], tree["normalizer"]  # the run's own statistics
        resumed_from = f"{workdir} step {start}"
        run_file = workdir / "run.json"
        previous = fileio.read_json(run_file) if run_file.is_file() else {}
        normalization = previous.get("normalization", {"source": "the checkpoint's statistics"})
    else:
        state = fresh_state(cfg)
        normalizer, normalization = data.normalizer, data.normalization
        resumed_from = None
        if init_from is not None:
            # a pretrained tokenizer keeps the statistics its weights were trained with
            state, pretrained_norm = _init_from(Path(init_from), state, cfg)
            if pretrained_norm is not None:
                normalizer = pretrained_norm
                normalization = {"mode": cfg.data.normalization, "path": str(init_from),
                                 "source": "the statistics stored with the --init-from weights"}
            resumed_from = f"init from {init_from}"
        start = 0
    data.normalizer = normalizer
    normalization = {**normalization, "fingerprint": normalizer.fingerprint()}
    iterator = _batch_iterator(data, cfg)
    if data_state is not None:
        iterator.set_state(data_state)
    state = jax.device_put(state, repl)
    normalizer = jax.device_put(normalizer, repl)  # saved with the state, on the same mesh
    state = loop.state_ready(state)
    run = run_metadata(
        {
            "tokenizer": config_base.to_dict(cfg),
            "real": str(real_root),
            "synthetic": None if synthetic_root is None else str(synthetic_root),
            "init_from": None if init_from is None else str(init_from),
        },
        cfg.run.seed,
    )
    if distributed.is_primary():
        fileio.write_json(
            workdir / "run.json", {**run, "normalization": normalization, "clips": data.report}
        )
        truncate_jsonl(workdir / LOG, start)

    config_dict = config_base.to_dict(cfg)
    end = cfg.run.steps if max_steps is None else min(cfg.run.steps, max_steps)
    state, last = loop.run_steps(
        step_fn,
        state,
        iterator,
        mesh,
        start=start,
        end=end,
        batch_keys=("features", "source"),
        log_path=workdir / LOG,
        log_every=cfg.run.log_every,
        checkpoint_every=cfg.run.checkpoint_every,
        save=lambda done, st, data_state: ckpt.save(
            done, _checkpoint_tree(st, normalizer), data_state, config_dict
        ),
        postfix=lambda m: {
            "loss": f"{m['loss']:.4f}",
            "ppl": f"{m['perplexity']:.0f}",
            "dead": int(m["dead_codes_reset"]),
        },
        desc="tokenizer",
        progress=progress,
        step_args=(sharding.put_replicated(run_values(cfg), mesh),),
    )
    ckpt.close()
    return {
        "workdir": str(workdir),
        "steps": end,
        "resumed_from": resumed_from,
        "last": last,
        "data": data.report,
        "skipped": sum(len(r["skipped"]) for r in data.report.values()),
    }


# --------------------------------------------------------------------------------------------
# Evaluation


CROP_MODES = ("whole", "eval")


def evaluation_crops(items: list, features: dict, seed: int = 0, repeat: int = 0,
                     unit: int = 4) -> list[np.ndarray]:
    """T2M-GPT's evaluation crops: for each protocol item (`data.text_motion.build_eval_items`:
    40 <= frames < 200) the (m, 263) features that repeat `repeat` of the protocol (seed `seed`)
    draws for it: m a multiple of `unit` (one unit shorter with probability 1/3), random offset."""
    from bmocap_jax.data import text_motion as tm

    source = tm.TextMotionEvalSource(
        items, features, None, None, None, seed=seed, repeat=repeat, unit_length=unit
    )
    out = []
    for i, item in enumerate(items):
        offset, m = source.crop(i)
        out.append(features[item.clip_id][item.start + offset : item.start + offset + m])
    return out


def evaluate(
    tokenizer: Tokenizer,
    root: str | Path,
    split: str = "test",
    batch_size: int = 16,
    groups: dict[str, str] | None = None,
    clips: list | None = None,
    crops: str = "whole",
    seed: int = 0,
) -> dict:
    """Reconstruct clips, decode with the 263-dim codec, report the errors of
    `evaluation.reconstruction` (mm) and code use.

    crops='whole': every clip of the split whole (cropped to a multiple of 4 frames), like the
    paper's Motion-X++ numbers; 'eval': T2M-GPT's evaluation crops of the captioned clips
    (`evaluation_crops`, the protocol's first repeat for `seed`), each reconstructed on its own.
    Errors pool every valid frame and joint of all clips (root_fde_mm: the mean over clips);
    `mpjpe_mm` = `mpjpe_global_mm`, the paper's number. Clips are evaluated in padded batches
    with masks (equal to evaluating each alone).
    """
    from bmocap_jax.evaluation import metrics, reconstruction

    if crops not in CROP_MODES:
        raise ConfigError(f"crops must be one of {CROP_MODES}, got {crops!r}")
    data = None
    if clips is None:
        result = layout.load_split(root, split, min_frames=tokenizer.downsampling,
                                   captions=crops == "eval")
        clips = result.clips
        data = pipelines.report_skipped(result, root, split, "the results' 'data'")
    if crops == "eval":
        from bmocap_jax.data import text_motion as tm

        items = tm.build_eval_items(clips)
        features = {c.id: c.features for c in clips}
        feats = evaluation_crops(items, features, seed, unit=tokenizer.downsampling)
        clip_of = [it.clip_id for it in items]
    else:
        feats = [c.features for c in clips]
        clip_of = [c.id for c in clips]
    if not feats:
        raise DataError(f"{root} [{split}]: no clip to evaluate ({crops} crops)")
    groups = layout.read_groups(root) if groups is None else groups
    sums: dict[str, dict[str, float]] = {}
    frames: dict[str, int] = {}
    fde = []
    all_codes, all_masks = [], []
    for padded, mask, idx in pipelines.iterate_padded(
        feats, batch_size, multiple=tokenizer.downsampling
    ):
        recon, codes = tokenizer.reconstruct_raw(padded, mask)
        errors = {k: np.asarray(v) for k, v in
                  reconstruction.clip_errors(recon, padded, mask).items()}
        for b, i in enumerate(idx):
            if i < 0:
                continue
            n = int(mask[b].sum())
            fde.append(float(errors["root_fde_mm"][b]))
            for key in ("all", groups.get(clip_of[i])):
                if key is None:
                    continue
                row = sums.setdefault(key, {})
                for name in reconstruction.ERROR_NAMES[:3]:
                    row[name] = row.get(name, 0.0) + float(errors[name][b]) * n
                frames[key] = frames.get(key, 0) + n
        valid = idx >= 0
        all_codes.append(codes[valid])
        all_masks.append(mask[:, :: tokenizer.downsampling][valid])
    codes = np.concatenate([c.reshape(-1) for c in all_codes])
    cmask = np.concatenate([m.reshape(-1) for m in all_masks])
    used = codes[cmask]
    pooled = {name: sums["all"][name] / frames["all"] for name in sums["all"]}
    by_group = {
        g: sums[g]["mpjpe_global_mm"] / frames[g] for g in sorted(sums) if g != "all"
    }
    return {
        **pooled,
        "root_fde_mm": float(np.mean(fde)),
        "mpjpe_mm": pooled["mpjpe_global_mm"],
        "mpjpe_mm_by_group": by_group,
        "frames_by_group": {g: frames[g] for g in by_group},
        "utilization": metrics.codebook_utilization(used, tokenizer.num_codes),
        "perplexity": metrics.perplexity(used, tokenizer.num_codes),
        "clips": len(feats),
        "frames": frames["all"],
        "num_codes": tokenizer.num_codes,
        "split": split,
        "crops": crops,
        **({"data": data} if data is not None else {}),
    }


def tokenizer_hash(tokenizer: Tokenizer) -> str:
    """The tokenizer's identity for token folders: its model + quantizer config (not how it
    computes: `configs.base.COMPUTE_FIELDS`) and codebook
    (`data.text_tokens.tokenizer_fingerprint`)."""
    from bmocap_jax.data import text_tokens

    return text_tokens.tokenizer_fingerprint(
        config_base.identity_fields(config_base.to_dict(tokenizer.config.model)),
        config_base.to_dict(tokenizer.config.quantizer),
        np.asarray(tokenizer.variables["codebook"]["quantizer"]["codewords"]),
    )


def crop_window(seed: int, clip_id: str, frames: int, unit: int) -> tuple[int, int]:
    """(offset, length) of a clip's one crop: length floor(frames / unit) * unit, offset uniform
    in [0, frames - length] from numpy.random.default_rng([seed, crc32(clip_id)]) only (so it
    does not depend on clip order or batching)."""
    import zlib

    length = (frames // unit) * unit
    rng = np.random.default_rng([int(seed), zlib.crc32(clip_id.encode("utf-8"))])
    return int(rng.integers(0, frames - length + 1)), length


def tokenize_dataset(
    tokenizer: Tokenizer,
    root: str | Path,
    out: str | Path,
    split: str = "train",
    *,
    seed: int = 0,
    batch_size: int = 16,
    min_frames: int = 40,
    max_frames: int = 200,
    progress: bool = True,
) -> dict:
    """T2M-GPT's dataset_tokenize.py: the clips of SPLIT with min_frames <= frames < max_frames,
    each cropped once (`crop_window`), encoded in eval mode in padded batches -> OUT/ID.npy
    (int32, (L,)); then OUT/tokens.json (written last; format in data/text_tokens.py and
    docs/generator.md). Other clips are listed under `skipped` with the reason."""
    from tqdm import tqdm

    from bmocap_jax.data import text_tokens

    if batch_size < 1:
        raise ConfigError(f"--batch-size must be at least 1, got {batch_size}")
    unit = tokenizer.downsampling
    if min_frames < unit or max_frames <= min_frames:
        raise ConfigError(
            f"frame limits must satisfy {unit} <= min_frames < max_frames, "
            f"got {min_frames} and {max_frames}"
        )
    result = layout.load_split(root, split, captions=True)
    skipped = [{"id": p.id, "reason": p.reason} for p in result.problems]
    counts = {"too_short": 0, "too_long": 0, "problems": len(result.problems)}
    clips, crops = [], []
    for clip in result.clips:
        n = clip.num_frames
        if n < min_frames:
            counts["too_short"] += 1
            skipped.append({"id": clip.id, "reason": f"too short: {n} frames < {min_frames}"})
        elif n >= max_frames:
            counts["too_long"] += 1
            skipped.append({"id": clip.id, "reason": f"too long: {n} frames >= {max_frames}"})
        else:
            clips.append(clip)
            crops.append(crop_window(seed, clip.id, n, unit))
    if not clips:
        raise DataError(
            f"{root} [{split}]: no clip with {min_frames} <= frames < {max_frames} to tokenize "
            f"({result.summary()}; {counts['too_short']} too short, {counts['too_long']} too long)"
        )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / text_tokens.INDEX_FILE).unlink(missing_ok=True)  # no index until every file is new
    feats = [c.features[o : o + m] for c, (o, m) in zip(clips, crops)]
    entries: list[dict | None] = [None] * len(clips)
    batches = pipelines.iterate_padded(feats, batch_size, multiple=unit)
    total = -(-len(feats) // batch_size)
    for padded, mask, idx in tqdm(batches, total=total, desc="tokenize", disable=not progress):
        codes = np.asarray(tokenizer.encode_raw(padded, mask))
        for b, i in enumerate(idx):
            if i < 0:
                continue
            clip, (offset, length) = clips[i], crops[i]
            row = codes[b, : length // unit].astype(np.int32)
            fileio.save_npy(out / f"{clip.id}.npy", row)
            entries[i] = {
                "id": clip.id,
                "source_frames": clip.num_frames,
                "offset": offset,
                "frames": length,
                "num_tokens": int(row.shape[0]),
                "captions": [
                    {"text": c.text, "tokens": list(c.tokens), "start": c.start, "end": c.end}
                    for c in clip.captions
                ],
            }
    index = {
        "format": text_tokens.FORMAT,
        "version": text_tokens.VERSION,
        "tokenizer_config": config_base.to_dict(tokenizer.config),
        "tokenizer_hash": tokenizer_hash(tokenizer),
        "num_codes": int(tokenizer.num_codes),
        "downsampling": int(unit),
        "dataset": str(Path(root).resolve()),
        "split": split,
        "seed": int(seed),
        "min_frames": int(min_frames),
        "max_frames": int(max_frames),
        "counts": {"clips": len(entries), "skipped": len(skipped), **counts},
        "clips": entries,
        "skipped": skipped,
    }
    fileio.write_json(out / text_tokens.INDEX_FILE, index)  # last: a folder without it is none
    return {
        "clips": len(entries),
        "skipped": len(skipped),
        **counts,
        "split": split,
        "seed": int(seed),
        "min_frames": int(min_frames),
        "max_frames": int(max_frames),
        "tokenizer_hash": index["tokenizer_hash"],
        "out": str(out),
    }


def reconstruct_clips(
    tokenizer: Tokenizer, features: list[np.ndarray], batch_size: int = 16
) -> list[np.ndarray]:
    """Whole-clip reconstructions (unnormalised), each as long as its input: the clip is
    reconstructed cropped to a multiple of 4 frames and its last 0-3 frames repeat the last
    reconstructed frame."""
    out: list[np.ndarray | None] = [None] * len(features)
    for padded, mask, idx in pipelines.iterate_padded(
        features, batch_size, multiple=tokenizer.downsampling
    ):
        recon, _ = tokenizer.reconstruct_raw(padded, mask)
        for b, i in enumerate(idx):
            if i < 0:
                continue
            n_valid = int(mask[b].sum())
            rec = recon[b, :n_valid]
            extra = features[i].shape[0] - n_valid
            out[i] = np.concatenate([rec, np.repeat(rec[-1:], extra, axis=0)]) if extra else rec
    return out


def reconstruction_fid(
    tokenizer: Tokenizer,
    evaluator_path: str | Path,
    root: str | Path,
    split: str = "test",
    seed: int = 0,
    repeats: int = 20,
    crops: str = "whole",
) -> dict:
    """Reconstruction FID (and R-precision of the reconstructions) with a text-motion evaluator,
    through the same protocol as `bmocap eval motions` (20 repeats, 95% intervals).

    crops='whole': whole clips are reconstructed once and cut like the ground truth; 'eval':
    every repeat's crop is reconstructed on its own (T2M-GPT's VQ evaluation)."""
    from bmocap_jax.data import text_motion as tm
    from bmocap_jax.evaluation import protocol
    from bmocap_jax.interop.t2m_evaluator import load_evaluator

    evaluator = load_evaluator(evaluator_path)
    loaded = layout.load_split(root, split, captions=True, min_frames=tokenizer.downsampling)
    items = tm.build_eval_items(loaded.clips)
    if len(items) < 32:
        raise DataError(
            f"{root} [{split}]: {len(items)} captioned clips with 40 <= frames < 200; "
            "FID needs at least 32"
        )
    features = {c.id: c.features for c in loaded.clips}
    if crops == "eval":
        unit = protocol.unit_length(evaluator)

        def recon(repeat, _captions):
            cut = evaluation_crops(items, features, seed, repeat, unit)
            return {it.name: r for it, r in zip(items, reconstruct_clips(tokenizer, cut))}

        window = "full"
    elif crops == "whole":
        recon = dict(zip(features, reconstruct_clips(tokenizer, list(features.values()))))
        window = "match"
    else:
        raise ConfigError(f"crops must be one of {CROP_MODES}, got {crops!r}")
    results = protocol.evaluate(evaluator, items, features, recon, repeats=repeats, seed=seed,
                                pred_window=window)
    pred, gt = results["pred"], results["gt"]
    return {
        "fid": pred["fid"]["mean"],
        "fid_ci95": pred["fid"]["ci95"],
        "r_precision_top1": pred["r_precision_top1"]["mean"],
        "r_precision_top1_real": gt["r_precision_top1"]["mean"],
        "crops": crops,
        "evaluation": results,
    }


def encode_file(tokenizer: Tokenizer, features: Path, out: Path) -> dict:
    """Codes of a (T, 263) or (N, T, 263) feature file (cropped to a multiple of the
    downsampling)."""
    feats = layout.validate_features(
        layout.load_npy(features), str(features), min_frames=tokenizer.downsampling
    )
    single = feats.ndim == 2
    batch = feats[None] if single else feats
    n = (batch.shape[1] // tokenizer.downsampling) * tokenizer.downsampling
    codes = tokenizer.encode_raw(batch[:, :n])
    codes = codes[0] if single else codes
    fileio.save_npy(out, codes)
    return {
        "shape": codes.shape,
        "frames": n,
        "cropped_from": batch.shape[1] if n != batch.shape[1] else None,
    }


def decode_file(tokenizer: Tokenizer, codes_path: Path, out: Path) -> dict:
    """Unnormalised features of an (L,) or (N, L) code file."""
    codes = layout.load_npy(codes_path)
    if codes.ndim not in (1, 2) or not np.issubdtype(codes.dtype, np.integer):
        raise DataError(
            f"{codes_path}: expected integer codes of shape (L,) or (N, L), "
            f"got {codes.dtype} {codes.shape}"
        )
    if codes.size and (codes.min() < 0 or codes.max() >= tokenizer.num_codes):
        raise DataError(
            f"{codes_path}: codes must lie in [0, {tokenizer.num_codes}), "
            f"got [{codes.min()}, {codes.max()}]"
        )
    feats = tokenizer.decode_raw(codes)
    fileio.save_npy(out, feats)
    return {"shape": feats.shape}
