"""`bmocap synth DATA OUT`: poses -> evolution -> filtering -> motions -> trajectory -> features."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from bmocap_jax.cli.arguments import (
    add_prior_arguments,
    add_strict_argument,
    positive_float,
    positive_int,
    prior_from_args,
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
    add_strict_argument(p)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="e.g. --set evolution.generations=5 --set synthesis.frames=65")
    add_prior_arguments(p)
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


def run(args: argparse.Namespace) -> int:
    if args.trajectory is None and not args.no_trajectory:
        raise ConfigError(
            "give --trajectory WORKDIR (train one with 'bmocap trajectory train') "
            "or --no-trajectory"
        )
    cfg = resolve_config(args)
    synth.check_config(cfg)
    prior = prior_from_args(args)
    summary = synth.synthesize_dataset(
        args.data, args.out, cfg, prior, args.trajectory, strict=args.strict,
        calibrate_knees=args.calibrate_knees,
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
        print(
            f"{summary['complete_shards']}/{summary['shards']} shards complete in {args.out}; "
            "run again to continue"
        )
    return 0
