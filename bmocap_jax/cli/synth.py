"""`bmocap synth DATA OUT`: poses -> evolution -> filtering -> motions -> trajectory -> features."""

from __future__ import annotations

import argparse
import dataclasses
import re
from pathlib import Path

from bmocap_jax.cli.arguments import (
    add_distributed_arguments,
    add_prior_arguments,
    add_strict_argument,
    positive_float,
    positive_int,
    prior_from_args,
    start_distributed,
)
from bmocap_jax.configs import base as config_base
from bmocap_jax.errors import ConfigError
from bmocap_jax.stages import synth


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth", help="synthesise motion from a dataset's poses (HumanML3D layout out)"
    )
    p.add_argument(
        "data", type=Path, help="source dataset (HumanML3D layout; its new_joints are used)"
    )
    p.add_argument(
        "out",
        type=Path,
        help="output folder (re-running resumes: finished shards are checked against their "
        "manifests and redone when a file is missing or damaged)",
    )
    p.add_argument(
        "--multiplier",
        type=positive_float,
        default=None,
        help="synthetic rows per real row, a finite number > 0 (the paper: 64)",
    )
    p.add_argument("--seed", type=int, default=None, help="seed (the paper: 111)")
    p.add_argument(
        "--trajectory",
        type=Path,
        default=None,
        help="a trained trajectory model (bmocap trajectory train); "
        "required unless --no-trajectory",
    )
    p.add_argument(
        "--no-trajectory", action="store_true", help="keep the pelvis-centred still root (ablation)"
    )
    p.add_argument("--split", default=None, help="source split (default train)")
    p.add_argument(
        "--shard-clips",
        type=positive_int,
        default=None,
        help="source clips per shard, >= 1 (default 32; rounded up to whole groups)",
    )
    p.add_argument(
        "--group-clips",
        type=positive_int,
        default=None,
        help="source clips evolved together as one largefiles group, >= 1 (default 16)",
    )
    p.add_argument(
        "--calibrate-knees", action="store_true",
        help="estimate the prior check's knee offsets from the source clips' straight-knee "
        "frames (default: the SMPL skeleton's, right for HumanML3D)",
    )
    p.add_argument(
        "--worker", default=None, metavar="I/N",
        help="synthesise only shards I, I+N, I+2N, ... (worker I of N, 0 <= I < N); the last "
        "worker to finish writes the split files, Mean/Std and summary (default: one worker per "
        "process of a JAX multi-process run, else 0/1)",
    )
    p.add_argument(
        "--finalize-only", action="store_true",
        help="synthesise nothing: check every finished shard and, if none is missing, write the "
        "split files, Mean/Std and summary (exit status 1 when some are missing)",
    )
    add_strict_argument(p)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="e.g. --set evolution.generations=5 --set synthesis.frames=65")
    add_prior_arguments(p)
    add_distributed_arguments(p)
    p.set_defaults(func=run)


def resolve_config(args: argparse.Namespace) -> synth.SynthConfig:
    overrides = list(args.overrides)
    for name, value in (
        ("synthesis.multiplier", args.multiplier),
        ("seed", args.seed),
        ("split", args.split),
        ("shard_clips", args.shard_clips),
        ("synthesis.group_clips", args.group_clips),
    ):
        if value is not None:
            overrides.append(f"{name}={value}")
    cfg = config_base.apply_overrides(synth.SynthConfig(), overrides)
    if cfg.seed != cfg.evolution.seed:
        cfg = dataclasses.replace(cfg, evolution=dataclasses.replace(cfg.evolution, seed=cfg.seed))
    return cfg


def parse_worker(text: str) -> tuple[int, int]:
    """'I/N' -> (I, N); anything else, or not 0 <= I < N, is a ConfigError naming --worker."""
    match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
    if match is None or not int(match[1]) < int(match[2]):
        raise ConfigError(f"--worker: expected {synth.WORKER_FORM}, got {text!r}")
    return int(match[1]), int(match[2])


def resolve_worker(args: argparse.Namespace) -> tuple[int, int]:
    if args.finalize_only:
        if args.worker is not None:
            raise ConfigError("--finalize-only synthesises nothing; give it without --worker")
        return 0, 1
    return synth.default_worker() if args.worker is None else parse_worker(args.worker)


def run(args: argparse.Namespace) -> int:
    if args.trajectory is None and not args.no_trajectory:
        raise ConfigError(
            "give --trajectory WORKDIR (train one with 'bmocap trajectory train') "
            "or --no-trajectory"
        )
    if not args.finalize_only:
        start_distributed(args)  # before resolve_worker: its default is the process slot
    worker = resolve_worker(args)
    cfg = resolve_config(args)
    synth.check_config(cfg)
    prior = prior_from_args(args)
    summary = synth.synthesize_dataset(
        args.data, args.out, cfg, prior, args.trajectory, strict=args.strict,
        calibrate_knees=args.calibrate_knees, worker=worker, finalize_only=args.finalize_only,
    )
    if summary["redone_shards"]:
        print(
            f"redid {len(summary['redone_shards'])} finished shard(s) whose files were missing "
            f"or damaged: {', '.join(f'{s:05d}' for s in summary['redone_shards'])}"
        )
    if summary["skipped_source_clips"]:
        print(
            f"skipped {summary['skipped_source_clips']} of "
            f"{summary['skipped_source_clips'] + summary['source_clips']} listed source clips "
            f"(listed under 'clips' in {args.out / 'provenance.json'})"
        )
    if summary.get("complete"):
        print(
            f"wrote {summary['motions']} motions ({summary['frames']} frames, "
            f"{summary['multiplier_achieved']:.1f}x "
            f"the {summary['source_frames']} source frames) to {args.out}; "
            f"retention {summary['retention']:.2%}"
        )
        if "physics" in summary:
            print("physics of the synthetic clips vs the source clips:")
            print(summary["physics"]["markdown"], end="")
    else:
        print(progress_line(summary, args.out, worker, args.finalize_only))
        return 1 if args.finalize_only else 0
    return 0


def progress_line(summary: dict, out: Path, worker: tuple[int, int], finalize_only: bool) -> str:
    line = f"{summary['complete_shards']}/{summary['shards']} shards complete in {out}"
    i, n = worker
    if finalize_only:
        return line
    if any(s % n == i for s in summary["missing_shards"]):
        return line + "; run again to continue"
    return line + f"; worker {i}/{n} has done its shards"
