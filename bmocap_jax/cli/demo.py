"""`bmocap demo`: the whole pipeline on the embedded dataset (bmocap_jax.stages.demo)."""

from __future__ import annotations

import argparse
from pathlib import Path

from bmocap_jax.stages import demo


def register(sub: argparse._SubParsersAction) -> None:
    cmd = sub.add_parser("demo", help="run the whole pipeline on the embedded dataset")
    cmd.add_argument(
        "--out",
        type=Path,
        default=demo.DEFAULT_OUT,
        help=f"output folder (default ./{demo.DEFAULT_OUT})",
    )
    cmd.add_argument("--quick", action="store_true", help="the about-a-minute version")
    cmd.add_argument("--seed", type=int, default=0)
    cmd.add_argument(
        "--data",
        type=Path,
        default=None,
        help="a real HumanML3D folder instead of the embedded data",
    )
    cmd.add_argument(
        "--no-shared",
        action="store_true",
        help="ignore the shared real data (HumanML3D samples, pose prior), as on a fresh machine",
    )
    cmd.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    demo.run_demo(args.out, args.quick, args.seed, args.data, shared=not args.no_shared)
    return 0
