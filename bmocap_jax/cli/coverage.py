"""`bmocap coverage REAL SYN --out DIR`: per-bone direction coverage of SYN against REAL.

REAL and SYN are HumanML3D-layout folders (every clip in new_joints/) or .npy joint files. Writes
DIR/coverage.md, DIR/coverage.csv and DIR/<bone>.png; the limb bones' local frames use the pose
prior's helper vectors, so the command takes the prior options of `bmocap prior check`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bmocap_jax.cli.arguments import add_prior_arguments, prior_from_args
from bmocap_jax.stages import coverage
from bmocap_jax.synthesis import coverage as cov


def register(sub: argparse._SubParsersAction) -> None:
    cmd = sub.add_parser(
        "coverage", help="per-bone direction coverage (JS, TV, expansion) of SYN vs REAL"
    )
    cmd.add_argument(
        "real", type=Path, help="HumanML3D-layout folder or .npy joints (the original set)"
    )
    cmd.add_argument(
        "synthetic", type=Path, help="HumanML3D-layout folder or .npy joints (the augmented set)"
    )
    cmd.add_argument("--out", type=Path, required=True, help="output folder")
    cmd.add_argument(
        "--bones",
        nargs="+",
        default=list(cov.DEFAULT_FIGURE_BONES),
        help="bones to plot: 'parent->child' names or child joint names (default: both forearms)",
    )
    add_prior_arguments(cmd)
    cmd.set_defaults(func=run_coverage)


def run_coverage(args: argparse.Namespace) -> int:
    prior = prior_from_args(args)
    result = coverage.write_coverage(args.real, args.synthetic, args.out, args.bones, prior)
    table = result["table"]
    m = table.mean
    print(f"wrote {args.out}/coverage.md, coverage.csv and {result['figures']} figures "
          f"({table.real_frames} real, {table.synthetic_frames} synthetic frames)")
    print(
        f"mean JS {100 * m['js']:.2f}%, TV {100 * m['tv']:.2f}%, "
        f"expansion {100 * m['expansion']:.2f}%"
    )
    return 0
