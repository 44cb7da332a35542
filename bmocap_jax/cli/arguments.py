"""Arguments that several commands share (the one CLI module the command modules import)."""

from __future__ import annotations

import argparse
from pathlib import Path

from bmocap_jax.errors import ConfigError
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


def check_resume(workdir: Path, resume: bool, checkpoints: str = "checkpoints") -> None:
    """A training command starts a run in an empty workdir, or continues one with --resume."""
    folder = workdir / checkpoints
    has_run = folder.is_dir() and any(folder.iterdir())
    if has_run and not resume:
        raise ConfigError(
            f"{workdir} already holds a run; "
            "pass --resume to continue it or choose another --workdir"
        )
    if resume and not has_run:
        raise ConfigError(f"--resume: {workdir} holds no checkpoint to continue")
