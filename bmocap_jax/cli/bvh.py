"""`bmocap import-bvh` and `bmocap export-bvh`: BVH files <-> the HumanML3D dataset layout."""

from __future__ import annotations

import argparse
from pathlib import Path

from bmocap_jax.cli.arguments import add_bvh_limit_arguments, bvh_limits_from_args, positive_float
from bmocap_jax.data import bvh
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.stages import bvh_import


def _units(value: str) -> str | float:
    if value == "auto" or value in bvh.UNITS:
        return value
    try:
        return float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{value!r}: use auto, {', '.join(bvh.UNITS)} or metres per unit"
        ) from None


def register(sub: argparse._SubParsersAction) -> None:
    imp = sub.add_parser(
        "import-bvh",
        help="BVH files or folders -> a HumanML3D-layout dataset (new_joints, new_joint_vecs, ...)",
        description="Import BVH motion capture into the HumanML3D layout: joint mapping to the 22 "
        "HumanML3D joints, metres, Y up, 20 fps (SLERP), then the 263-dim features. Writes "
        "new_joints/, new_joint_vecs/, joints/ (mapped joints before processing), SPLIT.txt, "
        "texts/ (with --captions), groups.csv (with --group), report.json and report.md.",
    )
    imp.add_argument("inputs", nargs="+", type=Path, metavar="FILES_OR_DIRS")
    imp.add_argument(
        "--out", type=Path, required=True, help="dataset folder (created; existing clips are kept)"
    )
    imp.add_argument(
        "--map", type=Path, default=None, help="JSON joint map {target joint: source joint}"
    )
    imp.add_argument(
        "--skeleton",
        default="auto",
        choices=("auto", "heuristic", *bvh.BUILTIN_MAPS),
        help="built-in joint map to use (default: detected from the joint names)",
    )
    imp.add_argument(
        "--group", default=None, help="group name written to groups.csv for every clip"
    )
    imp.add_argument(
        "--captions",
        type=Path,
        default=None,
        help="captions: JSON {id: text or [texts]} or text lines 'ID<TAB>caption'",
    )
    imp.add_argument(
        "--units",
        type=_units,
        default="auto",
        help="auto (from the leg length), m, cm, mm, inch, cmu, or metres per unit",
    )
    imp.add_argument(
        "--up",
        default="auto",
        choices=("auto", *bvh.UP_AXES),
        help="up axis of the files (default: auto)",
    )
    imp.add_argument(
        "--positions",
        default="auto",
        choices=("auto", "replace", "add"),
        help="how position channels combine with OFFSETs (default: guessed per file)",
    )
    imp.add_argument("--split", default="all", help="split file to write the IDs to (default: all)")
    imp.add_argument(
        "--fps", type=positive_float, default=bvh.TARGET_FPS, help="output frame rate (default 20)"
    )
    imp.add_argument("--mode", choices=codec.MODES, default="reference", help="feature codec mode")
    add_bvh_limit_arguments(imp)
    imp.set_defaults(func=run_import)

    exp = sub.add_parser("export-bvh", help="joints (T,22,3) or features (T,263) .npy -> BVH file")
    exp.add_argument("motion", type=Path, metavar="JOINTS_OR_FEATURES.npy")
    exp.add_argument("out", type=Path, metavar="OUT.bvh")
    exp.add_argument(
        "--fps", type=positive_float, default=bvh.TARGET_FPS, help="frame rate (default 20)"
    )
    exp.add_argument(
        "--units", choices=tuple(bvh.UNITS), default="m", help="BVH length unit (default m)"
    )
    exp.add_argument(
        "--order", default="ZYX", help="Euler channel order of the joints (default ZYX)"
    )
    exp.add_argument(
        "--root-order", default="YXZ", help="Euler channel order of the root (default YXZ)"
    )
    exp.set_defaults(func=run_export)


def run_import(args: argparse.Namespace) -> int:
    summary = bvh_import.import_bvh_files(
        args.inputs,
        args.out,
        joint_map=args.map,
        skeleton=args.skeleton,
        group=args.group,
        captions=args.captions,
        units=args.units,
        up=args.up,
        positions=args.positions,
        split=args.split,
        fps=args.fps,
        mode=args.mode,
        limits=bvh_limits_from_args(args),
    )
    print(
        f"imported {summary['clips']} clip(s) into {args.out} ({summary['source_frames']} source "
        f"frames in {summary['seconds']:.1f} s, {summary['source_frames_per_second']:.0f} "
        f"frames/s); {summary['failed']} failed; see {args.out / bvh_import.REPORT_MD}"
    )
    return 1 if summary["failed"] else 0


def run_export(args: argparse.Namespace) -> int:
    motion = bvh.export_bvh_file(
        args.motion,
        args.out,
        fps=args.fps,
        units=args.units,
        order=args.order,
        root_order=args.root_order,
    )
    kind = "features" if motion.ndim == 2 else "joints"
    print(
        f"wrote {args.out}: {motion.shape[0]} frames from {kind} {motion.shape} at {args.fps:g} fps"
    )
    return 0
