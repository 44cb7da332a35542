"""`bmocap synth`: a synthetic dataset in the HumanML3D layout, written in resumable shards whose
motions do not depend on when they run. Layout and resume rules:
docs/synthesis.md#bmocap-synth-the-synthetic-dataset.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from bmocap_jax import fileio, rng
from bmocap_jax.configs import base as config_base
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import pipelines as data_pipelines
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.evaluation import physics
from bmocap_jax.features import normalization
from bmocap_jax.infra import distributed
from bmocap_jax.infra.logging import library_versions
from bmocap_jax.synthesis import coverage as coverage_lib
from bmocap_jax.synthesis import pipeline
from bmocap_jax.synthesis.evolution import EvolutionParams

SHARDS_DIR = "shards"
PROVENANCE_DIR = "provenance"
PHYSICS_CLIPS = 2000  # clips of each set (evenly sampled) in the physics comparison


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    synthesis: pipeline.SynthesisParams = pipeline.SynthesisParams()
    evolution: EvolutionParams = EvolutionParams()
    split: str = "train"  # source clips
    shard_clips: int = 32
    seed: int = 111


def shard_manifest(out: Path, shard: int) -> Path:
    return out / SHARDS_DIR / f"{shard:05d}.json"


WORKER_FORM = "I/N, worker I of N with 0 <= I < N (e.g. 0/4)"


def check_worker(worker) -> tuple[int, int]:
    """(i, n) as two ints if 0 <= i < n; else a ConfigError naming --worker."""
    try:
        i, n = worker
        ok = all(isinstance(v, int) and not isinstance(v, bool) for v in (i, n)) and 0 <= i < n
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ConfigError(f"worker (--worker) must be {WORKER_FORM}, got {worker!r}")
    return int(i), int(n)


def default_worker() -> tuple[int, int]:
    """(process index, process count) of the JAX multi-process runtime: (0, 1) without it."""
    return distributed.process_slot()


def worker_shards(num_shards: int, worker: tuple[int, int]) -> list[int]:
    """The shards worker (i, n) synthesises: i, i + n, i + 2n, ..."""
    i, n = check_worker(worker)
    return list(range(i, num_shards, n))


def missing_shards(out: Path, num_shards: int) -> list[int]:
    """Shards without a manifest (not finished)."""
    return [s for s in range(num_shards) if not shard_manifest(out, s).is_file()]


def check_config(cfg: SynthConfig) -> None:
    """Refuse settings that would write a wrong dataset (the flags are checked when parsed; this
    catches --set and library callers)."""
    multiplier = cfg.synthesis.multiplier
    if not (math.isfinite(multiplier) and multiplier > 0):
        raise ConfigError(
            f"synthesis.multiplier (--multiplier) must be a finite number > 0, got {multiplier}"
        )
    if cfg.shard_clips < 1:
        raise ConfigError(f"shard_clips (--shard-clips) must be at least 1, got {cfg.shard_clips}")
    if cfg.synthesis.frames < 2:
        raise ConfigError(f"synthesis.frames must be at least 2, got {cfg.synthesis.frames}")


def _file_record(data: bytes) -> dict:
    """A written file's manifest record, from its bytes in memory (not read back)."""
    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def shard_files(shard: int, ids: list[str]) -> list[str]:
    """The files (relative to OUT) that a shard writes."""
    rels = [f"{folder}/{i}.npy" for i in ids for folder in (layout.FEATURES_DIR, layout.JOINTS_DIR)]
    return rels + [f"{PROVENANCE_DIR}/{shard:05d}.npz"]


def shard_damage(out: Path, shard: int, sources: list[str]) -> str | None:
    """Why the finished shard `shard` cannot be kept (None when its manifest and every file it
    lists are there, with the recorded size and hash); a shard made from other source clips than
    `sources` is a DataError (the source split changed since)."""
    path = shard_manifest(out, shard)
    try:
        manifest = json.loads(path.read_text())
        ids, recorded = list(manifest["ids"]), manifest.get("files")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return f"its manifest {path} is unreadable ({type(exc).__name__})"
    if manifest.get("sources") != sources:
        raise DataError(
            f"{path}: shard {shard} was made from source clips {manifest.get('sources')}, but the "
            f"source split now gives {sources} (the source changed since); use another OUT"
        )
    if recorded is None:  # a manifest without sizes and hashes: the files its ids name
        recorded = {rel: {} for rel in shard_files(shard, ids)}
    for rel, want in recorded.items():
        file = out / rel
        if not file.is_file():
            return f"{rel} is missing"
        size = file.stat().st_size
        if "bytes" in want and size != want["bytes"]:
            return f"{rel} has {size} bytes, {want['bytes']} recorded"
        if "sha256" in want and fileio.file_sha256(file) != want["sha256"]:
            return f"{rel} differs from its recorded sha256"
    return None


def _recover_fn(trajectory: Path | None, height: str = "ground"):
    if trajectory is None:
        return None
    from bmocap_jax.stages.trajectory import load_trajectory_model
    from bmocap_jax.synthesis.trajectory import recover_trajectory

    model = load_trajectory_model(trajectory)
    # The heading of a pelvis-centred motion comes from its body (hips and shoulders), so the
    # encoded yaw rate is already exact; the model supplies the planar velocity (and the height
    # when synthesis.height is "trajectory").
    replace = ("root_linear_velocity",) + (("root_height",) if height == "trajectory" else ())
    return lambda feats: recover_trajectory(model, feats, replace=replace)


def group_shards(num_clips: int, shard_clips: int, group_clips: int) -> list[list[int]]:
    """Clip indices of each shard: ceil(shard_clips / group_clips) whole largefiles groups, so a
    group never spans two shards and its motions do not depend on shard_clips."""
    size = -(-shard_clips // group_clips) * group_clips
    return [list(range(i, min(i + size, num_clips))) for i in range(0, num_clips, size)]


def real_bone_histograms(clips, prior) -> np.ndarray:
    """(21, 121, 61) direction counts over every frame of the source clips (coverage selection
    favours parents in the bins these fill least)."""
    frames = np.concatenate([np.asarray(c.joints, np.float32) for c in clips])
    return coverage_lib.bone_histograms(frames, prior.frame_spec)


def _even_sample(items: list, n: int) -> list:
    return items[:: max(1, -(-len(items) // n))]


def physics_comparison(real_clips, synthetic_clips) -> dict:
    """Foot skating, penetration and floating of synthetic vs real joint clips (lists of
    (T, 22, 3)), each set evenly sampled to at most PHYSICS_CLIPS clips: {"real": {...},
    "synthetic": {...}, "table": {measure: {real, synthetic, ratio}}, "markdown": str}."""
    real = physics.clip_set_metrics(_even_sample(list(real_clips), PHYSICS_CLIPS))
    syn = physics.clip_set_metrics(_even_sample(list(synthetic_clips), PHYSICS_CLIPS))
    table = physics.compare_sets(real, syn)
    return {"real": real, "synthetic": syn, "table": table,
            "markdown": physics.format_comparison(table)}


def physics_of_folders(real: str | Path, synthetic: str | Path, split: str = "all") -> dict:
    """`physics_comparison` of two HumanML3D-layout folders' new_joints (`split` of each)."""
    sets = []
    for root in (Path(real), Path(synthetic)):
        ids = _even_sample(layout.read_split(root, split), PHYSICS_CLIPS)
        sets.append([layout.load_joints(root, i) for i in ids])
    return physics_comparison(*sets)


CALIBRATION_FRAMES = 20_000  # source frames (evenly sampled) the knee offsets are estimated on


def knee_calibration(prior, clips):
    """The prior with the knee offsets of the source clips' skeleton
    (`synthesis.prior.estimate_knee_offset` on up to CALIBRATION_FRAMES of their frames)."""
    from bmocap_jax.synthesis import prior as prior_lib

    frames = np.concatenate([c.joints for c in clips])
    step = max(1, -(-len(frames) // CALIBRATION_FRAMES))
    offsets = prior_lib.estimate_knee_offset(prior, frames[::step])
    print("knee calibration from the source clips: right {:.1f}, left {:.1f} degrees".format(
        *np.degrees(offsets)))
    return prior_lib.with_calibration(prior, knee_offset=offsets)


def synthesize_dataset(
    data: str | Path,
    out: str | Path,
    cfg: SynthConfig,
    prior,
    trajectory: str | Path | None = None,
    progress: bool = True,
    max_shards: int | None = None,
    strict: bool = False,
    calibrate_knees: bool = False,
    worker: tuple[int, int] = (0, 1),
    finalize_only: bool = False,
) -> dict:
    """Run (or resume) synthesis from DATA into OUT; returns a summary.

    `calibrate_knees` replaces the prior's knee offsets (those of the SMPL skeleton by default)
    by the ones the straight-knee frames of the source clips give (`knee_calibration`).

    Source clips the split lists but synthesis cannot use are printed (a count, on stderr) and
    listed under `clips` in OUT/provenance.json; with `strict` they are an error. On resume
    every finished shard is checked (`shard_damage`) and a shard with a missing or damaged file
    is synthesised again.

    `worker=(i, n)` synthesises (and checks) only shards i, i + n, i + 2n, ...; a shard's bytes
    do not depend on the worker. The split files, Mean/Std and summary are written only when
    every shard is finished; until then the summary lists `missing_shards` and one line on
    stderr says so. `finalize_only` synthesises nothing: it checks every finished shard (a
    damaged one counts as missing and is left for a re-run) and finalizes if none is missing.
    """
    check_config(cfg)
    worker = check_worker(worker)
    if finalize_only and worker != (0, 1):
        raise ConfigError("--finalize-only synthesises nothing; give it without --worker")
    data, out = Path(data), Path(out)
    loaded = layout.load_split(data, cfg.split, features=False, joints=True, min_frames=2)
    report = data_pipelines.clip_report(loaded, data, cfg.split, strict=strict)
    if not loaded.clips:
        raise DataError(f"{data} [{cfg.split}]: no source clips ({loaded.summary()})")
    clips = loaded.clips
    if calibrate_knees:
        prior = knee_calibration(prior, clips)
    config = {"synth": config_base.to_dict(cfg), "source": str(data), "prior": prior.name,
              "check_mode": prior.check_mode,
              "knee_offset_deg": [round(float(v), 3) for v in np.degrees(prior.knee_offset)],
              "trajectory": None if trajectory is None else str(trajectory)}
    previous = out / "provenance.json"
    if previous.is_file():
        saved = fileio.read_json(previous).get("config", {})
        changed = config_base.diff(saved, config)
        if changed:
            raise DataError(
                f"{out} was synthesised with other settings ({'; '.join(changed)}); use another OUT"
            )
    message = data_pipelines.skip_message(report, str(previous))
    if message:
        print(f"synth source: {message}", file=sys.stderr)
    shards = group_shards(len(clips), cfg.shard_clips, cfg.synthesis.group_clips)
    own = list(range(len(shards))) if finalize_only else worker_shards(len(shards), worker)
    damaged = _check_finished(out, shards, own, clips, progress, keep=finalize_only)
    if cfg.synthesis.height == "trajectory" and trajectory is None:
        raise ConfigError("synthesis.height=trajectory needs --trajectory (or another height)")
    if not finalize_only:
        recover = _recover_fn(None if trajectory is None else Path(trajectory),
                              cfg.synthesis.height)
        out.mkdir(parents=True, exist_ok=True)
        fileio.write_json(
            previous,
            {"config": config, "complete": False, "clips": {"source": report},
             "versions": library_versions()},
        )
        todo = [s for s in own if not shard_manifest(out, s).is_file()]
        _synthesize_shards(out, cfg, prior, recover, clips, shards, todo[:max_shards], progress)
    summary = finalize(
        out, len(shards), config, len(clips), sum(c.num_frames for c in clips), report,
        [] if finalize_only else damaged, real_clips=[c.joints for c in clips],
        damaged_shards=damaged if finalize_only else None,
    )
    summary["worker"] = list(worker)
    if not summary["complete"]:
        print(missing_line(out, summary["missing_shards"], len(shards)), file=sys.stderr)
    return summary


MISSING_SHOWN = 10  # shard numbers the stderr line names (the summary lists them all)


def missing_line(out: Path, missing: list[int], num_shards: int) -> str:
    """One line: which shards are not finished, and when the dataset gets finalized."""
    shown = ", ".join(f"{s:05d}" for s in missing[:MISSING_SHOWN])
    more = ", ..." if len(missing) > MISSING_SHOWN else ""
    return (
        f"{out}: {len(missing)} of {num_shards} shards not finished ({shown}{more}); the split "
        "files, Mean/Std and summary are written when the last worker finishes, or by re-running "
        "bmocap synth without --worker (or with --finalize-only)"
    )


def _check_finished(out: Path, shards: list[list[int]], numbers: list[int], clips, progress: bool,
                    keep: bool) -> list[int]:
    """The finished shards among `numbers` that fail `shard_damage`, each named on stderr. Their
    manifests are removed (so they are synthesised again) unless `keep`."""
    from tqdm import tqdm

    finished = [s for s in numbers if shard_manifest(out, s).is_file()]
    damaged = []
    for shard in tqdm(finished, desc="verify shards", disable=not progress or not finished):
        why = shard_damage(out, shard, [clips[i].id for i in shards[shard]])
        if why is None:
            continue
        then = ("re-run without --finalize-only to synthesise it again" if keep
                else "synthesising it again")
        print(f"{out}: shard {shard:05d} is damaged ({why}); {then}", file=sys.stderr)
        if not keep:
            shard_manifest(out, shard).unlink()
        damaged.append(shard)
    return damaged


def _synthesize_shards(out: Path, cfg: SynthConfig, prior, recover, clips,
                       shards: list[list[int]], todo: list[int], progress: bool) -> None:
    """Synthesise and write the shards `todo` (each seeded by its groups' clips, not by order)."""
    from tqdm import tqdm

    if not todo:
        return
    coverage = None
    if cfg.evolution.selection == "coverage":
        coverage = real_bone_histograms(clips, prior)
    key = rng.root_key(cfg.seed)
    # A shard's files are written on a second thread while the next shard is synthesised (its
    # JAX computations release the GIL). At most one shard waits to be written, its manifest
    # still last; the files are the same as when written in turn.
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="synth-write") as writer:
        pending = None
        for shard in tqdm(todo, desc="synth shards", disable=not progress):
            members = shards[shard]
            result = pipeline.synthesize(
                key,
                [clips[i].joints for i in members],
                cfg.synthesis,
                cfg.evolution,
                prior,
                recover,
                clip_indices=np.array(members),
                coverage=coverage,
            )
            _wait_for_write(pending)
            pending = writer.submit(
                _write_shard, out, shard, [clips[i].id for i in members], result
            )
        _wait_for_write(pending)


def _wait_for_write(pending) -> None:
    """Wait until the shard being written (a Future of `_write_shard`, or None) is on disk;
    its error, if any, is raised here."""
    if pending is not None:
        pending.result()


def _write_shard(out: Path, shard: int, sources: list[str], result: dict) -> None:
    """A shard's clips, its provenance arrays, and last its manifest (hashed in memory)."""
    ids = [f"syn_{shard:05d}_{k:04d}" for k in range(result["features"].shape[0])]
    files: dict[str, bytes] = {}
    for k, clip_id in enumerate(ids):
        files[f"{layout.FEATURES_DIR}/{clip_id}.npy"] = fileio.npy_bytes(
            np.asarray(result["features"][k], np.float32))
        files[f"{layout.JOINTS_DIR}/{clip_id}.npy"] = fileio.npy_bytes(
            np.asarray(result["new_joints"][k], np.float32))
    buf = io.BytesIO()
    np.savez(
        buf,
        group=np.array([sources[result["group_first_clip"][g]] for g in result["group"]]),
        source=np.array([sources[c] if c >= 0 else "" for c in result["source_clip"]]),
        **{k: result[k]
           for k in ("start_generation", "end_generation", "start_score", "end_score")},
    )
    files[f"{PROVENANCE_DIR}/{shard:05d}.npz"] = buf.getvalue()
    root = os.fspath(out)  # str joins: pathlib costs more than the write per small file
    fileio.write_many((os.path.join(root, rel), data) for rel, data in files.items())
    stats = result["stats"]
    fileio.write_json(
        shard_manifest(out, shard),
        {
            "shard": shard,
            "ids": ids,
            "files": {rel: _file_record(files[rel]) for rel in shard_files(shard, ids)},
            "sources": sources,
            "source_poses": result["source_poses"].tolist(),
            "population": result["population"].tolist(),
            "motions_wanted": result["wanted"].tolist(),
            "candidates": int(stats.candidates.sum()),
            "kept": int(stats.kept.sum()),
            "population_per_generation": stats.total_population.tolist(),
            "feature_moments": {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in
                                normalization.feature_moments(result["features"]).items()},
        },
    )


def finalize(
    out: Path,
    num_shards: int,
    config: dict,
    source_clips: int,
    source_frames: int,
    report: dict | None = None,
    redone_shards: list[int] | None = None,
    real_clips: list | None = None,
    damaged_shards: list[int] | None = None,
) -> dict:
    """When every shard is complete: split files, Mean/Std and the provenance summary (with
    `report`, the source clips skipped; `redone_shards`, those found damaged and redone;
    `real_clips`, the source joints, the physics of synthetic vs real under "physics").
    Otherwise nothing is written and `missing_shards` lists the shards without a manifest (and
    `damaged_shards`, counted as missing). Every file is written atomically, so two workers
    finalizing at once leave whole files."""
    missing = sorted(set(missing_shards(out, num_shards)) | set(damaged_shards or ()))
    summary = {"shards": num_shards, "complete_shards": num_shards - len(missing),
               "missing_shards": missing, "source_clips": source_clips,
               "source_frames": source_frames, "out": str(out),
               "skipped_source_clips": 0 if report is None else len(report["skipped"]),
               "redone_shards": list(redone_shards or [])}
    if missing:
        summary["complete"] = False
        return summary
    done = [fileio.read_json(shard_manifest(out, s)) for s in range(num_shards)]
    ids = [i for m in done for i in m["ids"]]
    layout.write_split(out, "all", ids)
    layout.write_split(out, "train", ids)
    candidates = sum(m["candidates"] for m in done)
    kept = sum(m["kept"] for m in done)
    per_gen = np.sum([m["population_per_generation"] for m in done], axis=0)
    if all("feature_moments" in m for m in done):  # every clip, merged in shard order
        moments = normalization.merge_moments(m["feature_moments"] for m in done)
        mean, std = normalization.group_averaged_stats_from_moments(moments)
    else:  # shards written before the manifests held moments: an even sample of clips
        sample = ids[:: max(1, len(ids) // 2000)]
        feats = np.concatenate([layout.load_features(out, i) for i in sample])
        mean, std = normalization.group_averaged_stats(feats)
    layout.write_mean_std(out, mean, std)
    rows = len(ids) * (config["synth"]["synthesis"]["frames"] - 1)
    summary.update(
        {
            "complete": True,
            "motions": len(ids),
            "frames": rows,
            "multiplier_achieved": rows / max(source_frames, 1),
            "candidates": candidates,
            "kept": kept,
            "retention": kept / candidates if candidates else float("nan"),
            "population_per_generation": per_gen.tolist(),
            "growth_per_generation": (per_gen[1:] / np.maximum(per_gen[:-1], 1)).round(4).tolist(),
        }
    )
    if real_clips is not None:
        synthetic = [layout.load_joints(out, i) for i in _even_sample(ids, PHYSICS_CLIPS)]
        summary["physics"] = physics_comparison(real_clips, synthetic)
    record = {"config": config, "complete": True, "summary": summary}
    if report is not None:
        record["clips"] = {"source": report}
    fileio.write_json(out / "provenance.json", {**record, "versions": library_versions()})
    return summary
