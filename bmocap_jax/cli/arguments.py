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


def add_generation_arguments(parser: argparse.ArgumentParser, samples: bool = True) -> None:
    """The generator, its tokenizer and text encoder, and (with `samples`) how many samples and
    how they are drawn: for `generate` and `continue`."""
    from bmocap_jax.stages import generate

    parser.add_argument(
        "--workdir",
        type=Path,
        required=True,
        help="a generator workdir, T2M-GPT's net_best_fid.pth or a converted T2M-GPT folder",
    )
    add_checkpoint_argument(parser)
    parser.add_argument(
        "--tokenizer",
        type=Path,
        required=True,
        help="the tokenizer workdir the generator's tokens came from, or T2M-GPT's VQ-VAE "
        "(.pth or converted folder)",
    )
    parser.add_argument(
        "--text-features-encoder",
        dest="encoder",
        choices=generate.ENCODER_KINDS,
        default=None,
        help="the text encoder (default: the one the generator workdir was trained with)",
    )
    parser.add_argument(
        "--clip",
        type=Path,
        default=None,
        help="CLIP ViT-B/32 weights (ViT-B-32.pt or an open_clip state_dict) for CLIP features",
    )
    parser.add_argument(
        "--meta",
        type=Path,
        default=None,
        help="T2M-GPT's meta folder (mean.npy, std.npy) for a T2M-GPT tokenizer without stats",
    )
    parser.add_argument(
        "--n-head", type=int, default=None, help="heads of a T2M-GPT .pth (default embed/64)"
    )
    if samples:
        parser.add_argument("--n", type=int, default=1, help="samples per prompt (default 1)")
        how = parser.add_mutually_exclusive_group()
        how.add_argument(
            "--seed", type=int, default=0, help="seed of the categorical draws (default 0)"
        )
        how.add_argument(
            "--greedy", action="store_true", help="argmax instead of sampling (deterministic)"
        )


def add_checkpoint_argument(parser: argparse.ArgumentParser) -> None:
    """Which checkpoint of a generator workdir to use."""
    parser.add_argument(
        "--checkpoint",
        choices=("latest", "best_fid"),
        default="latest",
        help="of a generator workdir: the latest checkpoint (default) or the one of the lowest "
        "validation FID (trained with --val-data; T2M-GPT evaluates its net_best_fid)",
    )


def add_sample_file_arguments(parser: argparse.ArgumentParser) -> None:
    """What is written beside each sample's features and joints."""
    parser.add_argument("--no-bvh", action="store_true", help="write no BVH files")
    parser.add_argument("--no-gif", action="store_true", help="write no GIFs")
    parser.add_argument("--gif-stride", type=int, default=1, help="keep every n-th frame in GIFs")
    parser.add_argument("--overwrite", action="store_true", help="write into an OUT with samples")


def generation_models(args: argparse.Namespace):
    """(generator, tokenizer, text encoder, encoder info) from `add_generation_arguments`' flags,
    every pairing checked."""
    from bmocap_jax.stages import generate

    generator = generate.load_generator_source(
        args.workdir, n_head=args.n_head, checkpoint=args.checkpoint
    )
    tokenizer = generate.load_tokenizer_source(args.tokenizer, meta=args.meta)
    generate.check_tokenizer(generator, tokenizer)
    encoder, info = generate.resolve_text_encoder(generator, args.encoder, args.clip)
    return generator, tokenizer, encoder, info


# --------------------------------------------------------------------------------------------
# Numeric flags checked where they are parsed (argparse `type=` functions): a bad value is an
# argparse error naming the flag and what it expects (usage line, exit status 2).


def _number(text: str, kind, expected: str):
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None


def positive_int(text: str) -> int:
    """argparse type: a whole number >= 1."""
    value = _number(text, int, "a whole number >= 1")
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    """argparse type: a whole number >= 0."""
    value = _number(text, int, "a whole number >= 0")
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}")
    return value


def finite_float(text: str) -> float:
    """argparse type: a finite number (no nan or inf)."""
    import math

    value = _number(text, float, "a finite number")
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    import math

    value = _number(text, float, "a finite number > 0")
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def add_distributed_arguments(parser: argparse.ArgumentParser) -> None:
    """--distributed and its coordinator flags, for the commands that run on several processes
    (the training commands and synth)."""
    group = parser.add_argument_group("several processes (JAX's multi-process runtime)")
    group.add_argument(
        "--distributed",
        action="store_true",
        help="run as one of several processes: one global device mesh, each process reading "
        "its part of every batch (also on when Slurm, Open MPI or JAX_COORDINATOR_ADDRESS with "
        "JAX_NUM_PROCESSES say there are several processes)",
    )
    group.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                       help="process 0's address and a free port (implies --distributed)")
    group.add_argument("--num-processes", type=positive_int, default=None, metavar="N")
    group.add_argument("--process-id", type=non_negative_int, default=None, metavar="I")


def start_distributed(args: argparse.Namespace) -> None:
    """Join the multi-process runtime when the flags or the cluster ask for it (says so on
    stderr); processes other than 0 then print nothing on stdout."""
    import os
    import sys

    from bmocap_jax.infra import distributed

    found = distributed.cluster_detected()
    if not (args.distributed or args.coordinator or found):
        return
    index, count = distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    import jax

    how = "flags" if (args.distributed or args.coordinator) else found
    print(
        f"process {index} of {count} (from {how}): {jax.device_count()} devices in all, "
        f"{jax.local_device_count()} here; process 0 writes the logs and records",
        file=sys.stderr,
    )
    if index:
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (for the rest of the process)


def add_strict_argument(parser: argparse.ArgumentParser) -> None:
    """--strict, for every command that reads a dataset split for training or synthesis."""
    parser.add_argument(
        "--strict",
        action="store_true",
        help="fail (exit 2) if any clip the split lists is missing, broken or too short, "
        "instead of skipping it; skipped clips are always counted on screen and listed in the "
        "run record",
    )


def add_bvh_limit_arguments(parser: argparse.ArgumentParser) -> None:
    """--max-frames, --max-joints, --max-depth, --max-values: the `data.bvh.BvhLimits` on each
    BVH file (import-bvh, render)."""
    from bmocap_jax.data import bvh

    for name, flag in bvh.LIMIT_FLAGS.items():
        parser.add_argument(
            flag,
            type=positive_int,
            default=None,
            metavar="N",
            help=f"{bvh.LIMIT_HELP[name]} (default {getattr(bvh.DEFAULT_LIMITS, name)})",
        )


def bvh_limits_from_args(args: argparse.Namespace):
    """The `BvhLimits` that `add_bvh_limit_arguments`' flags ask for."""
    from bmocap_jax.data import bvh

    return bvh.limits_with(**{name: getattr(args, name) for name in bvh.LIMIT_FLAGS})
