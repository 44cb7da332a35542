"""`bmocap sweep EXPERIMENT.py`: run every member of a tokenizer sweep and gather one table."""

from __future__ import annotations

import argparse
from pathlib import Path

from bmocap_jax.stages import sweep


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="run a seeded tokenizer sweep from an experiment file")
    p.add_argument(
        "experiment",
        type=Path,
        help="a file defining get_config() and sweep(), e.g. "
        "experiments/sweeps/codebook_size_sweep.py",
    )
    p.add_argument("--data", type=Path, required=True, help="real dataset")
    p.add_argument(
        "--synthetic",
        type=Path,
        default=None,
        help="synthetic dataset (members with ratio x:0 do not use it)",
    )
    p.add_argument("--workdir", type=Path, required=True)
    p.add_argument(
        "--eval-split",
        dest="eval_splits",
        action="append",
        default=None,
        help="split(s) to evaluate each member on "
        "(default: test; repeatable, e.g. --eval-split ood)",
    )
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="applied to every member before its own overrides")
    p.add_argument("--only", default=None, help="comma-separated member indices to run")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    only = None if args.only is None else [int(i) for i in args.only.split(",")]
    rows = sweep.run_sweep(
        args.experiment,
        args.workdir,
        args.data,
        args.synthetic,
        eval_splits=args.eval_splits or ["test"],
        extra_overrides=args.overrides,
        only=only,
    )
    print((args.workdir / "results.md").read_text() if rows else "no member ran")
    return 0
