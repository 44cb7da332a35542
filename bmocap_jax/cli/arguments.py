"""Arguments that several commands share (the one CLI module the command modules import)."""

from __future__ import annotations

import argparse
from pathlib import Path

from bmocap_jax.stages import pose_prior


def add_prior_arguments(parser: argparse.ArgumentParser) -> None:
    """--prior and --prior-dir, for every command that needs the pose prior."""
    parser.add_argument(
        "--prior",
        choices=pose_prior.PRIOR_KINDS,
        default="akhter-black",
        help="akhter-black: the .mat files (default); fallback: the built-in coarse "
        "cone prior, NOT the Akhter & Black model",
    )
    parser.add_argument(
        "--prior-dir",
        type=Path,
        default=None,
        help="folder with jointAngleModel_v2.mat and staticPose.mat "
        f"(default: ${pose_prior.ENV_VAR})",
    )


def prior_from_args(args: argparse.Namespace):
    """The prior the arguments ask for; says so when it is the fallback."""
    return pose_prior.resolve_prior(args.prior, args.prior_dir, announce=True)
