"""`bmocap make-toy-data` (the embedded dataset) and `bmocap data check` (dataset integrity)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import toy
from bmocap_jax.errors import DataError


def register(sub: argparse._SubParsersAction) -> None:
    make = sub.add_parser(
        "make-toy-data", help="write the embedded procedural dataset (HumanML3D layout)"
    )
    make.add_argument("out", type=Path)
    make.add_argument(
        "--clips", type=int, default=280, help="number of clips (default 280, 20 per family)"
    )
    make.add_argument("--seed", type=int, default=0)
    make.add_argument("--holdout", default=",".join(toy.DEFAULT_HOLDOUT),
                      help="comma-separated families kept out of train/val/test, in ood.txt "
                           f"(default {','.join(toy.DEFAULT_HOLDOUT)}; '' for none); "
                           f"families: {', '.join(toy.family_names())}")
    make.set_defaults(func=run_make_toy)

    check = sub.add_parser("data", help="dataset utilities")
    cmds = check.add_subparsers(dest="data_command", metavar="ACTION")
    cmds.required = True
    c = cmds.add_parser(
        "check",
        help="load a HumanML3D-layout folder and report missing or broken clips "
        "(exit 1 when it finds any)",
        description="Load every clip a split lists and report each missing, unreadable, "
        "mis-shaped or non-finite one with its reason. Exit status: 0 when every clip loads, "
        "1 when any problem was found (or no clip loads), 2 when the folder or split file is "
        "missing.",
    )
    c.add_argument("root", type=Path)
    c.add_argument("--split", default="all")
    c.add_argument("--joints", action="store_true", help="also check new_joints files")
    c.add_argument("--texts", action="store_true", help="also check texts files")
    c.set_defaults(func=run_check)


def run_make_toy(args: argparse.Namespace) -> int:
    if args.clips < 1:
        raise DataError("--clips must be at least 1")
    holdout = tuple(h for h in args.holdout.split(",") if h)
    summary = toy.write_toy_dataset(args.out, clips=args.clips, seed=args.seed, holdout=holdout)
    print(f"wrote {summary['clips']} clips ({summary['frames']} frames) to {args.out}")
    print("splits: " + ", ".join(f"{k} {v}" for k, v in summary["splits"].items()))
    return 0


def run_check(args: argparse.Namespace) -> int:
    result = layout.load_split(
        args.root, args.split, features=True, joints=args.joints, captions=args.texts
    )
    print(f"{args.root} [{args.split}]: {result.summary()}")
    for problem in result.problems[:20]:
        print(f"  {problem.id}: {problem.reason}")
    if len(result.problems) > 20:
        print(f"  ... {len(result.problems) - 20} more")
    if result.problems or not result.clips:
        print(f"{len(result.problems)} problem(s) found", file=sys.stderr)
        return 1
    return 0
