"""`bmocap render`: stick-figure animation (GIF, or MP4 with ffmpeg) of one or more motions."""

from __future__ import annotations

import argparse
from pathlib import Path

from bmocap_jax.cli.arguments import (
    add_bvh_limit_arguments,
    bvh_limits_from_args,
    positive_float,
    positive_int,
)
from bmocap_jax.skeleton import topology as topo
from bmocap_jax.stages import render


def register(sub: argparse._SubParsersAction) -> None:
    cmd = sub.add_parser(
        "render",
        help="animate motions side by side: joints (T,22,3) / features (T,263) .npy, or .bvh",
        description="Render one or more motions side by side as a stick-figure GIF (or MP4 when "
        "ffmpeg is installed). Feature files are decoded with the HumanML3D codec; BVH files are "
        "imported first (see import-bvh).",
    )
    cmd.add_argument("motions", nargs="+", type=Path, metavar="MOTION")
    cmd.add_argument("--out", type=Path, required=True, help="OUT.gif or OUT.mp4")
    cmd.add_argument(
        "--titles", nargs="+", default=None, help="one title per motion (default: file names)"
    )
    cmd.add_argument("--caption", default=None, help="text shown above the panels")
    cmd.add_argument(
        "--fps",
        type=positive_float,
        default=float(topo.FPS),
        help="frame rate of the motions (default 20)",
    )
    cmd.add_argument(
        "--stride", type=positive_int, default=1, help="keep every N-th frame (smaller files)"
    )
    cmd.add_argument("--dpi", type=positive_int, default=80, help="resolution (default 80)")
    cmd.add_argument(
        "--max-pixels",
        type=positive_int,
        default=render.MAX_PIXELS,
        metavar="N",
        help="most frames x width x height of the animation, which the GIF writer holds in "
        f"memory (default {render.MAX_PIXELS})",
    )
    add_bvh_limit_arguments(cmd)  # as import-bvh: the bounds on each BVH file
    cmd.set_defaults(func=run_render)


def run_render(args: argparse.Namespace) -> int:
    limits = bvh_limits_from_args(args)
    out = render.render_files(
        args.motions,
        args.out,
        args.titles,
        args.caption,
        args.fps,
        args.stride,
        args.dpi,
        limits=limits,
        max_pixels=args.max_pixels,
    )
    print(
        f"wrote {out['out']}: {out['motions']} motion(s), {out['frames']} frames at "
        f"{args.fps / args.stride:g} fps"
    )
    return 0
