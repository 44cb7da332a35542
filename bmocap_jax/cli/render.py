"""`bmocap render`: stick-figure animation (GIF, or MP4 with ffmpeg) of one or more motions."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from bmocap_jax.data import humanml3d as layout
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.skeleton import topology as topo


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
        "--fps", type=float, default=float(topo.FPS), help="frame rate of the motions (default 20)"
    )
    cmd.add_argument("--stride", type=int, default=1, help="keep every N-th frame (smaller files)")
    cmd.add_argument("--dpi", type=int, default=80, help="resolution (default 80)")
    cmd.set_defaults(func=run_render)


def load_joints_any(path: Path) -> np.ndarray:
    """Joints (T, 22, 3) from a joints .npy, a features .npy (decoded) or a .bvh (imported)."""
    if path.suffix.lower() == ".bvh":
        from bmocap_jax.data import bvh as bvh_io

        return bvh_io.import_bvh(path).new_joints
    arr = layout.load_npy(path)
    if arr.ndim == 2:
        feats = layout.validate_features(arr, str(path))
        return np.asarray(codec.decode(feats))
    if arr.ndim == 3:
        return layout.validate_joints(arr, str(path), min_frames=1)
    raise DataError(
        f"{path}: shape {arr.shape}, expected joints (T, 22, 3) or features (T, {codec.FEATURE_DIM})"
    )


def run_render(args: argparse.Namespace) -> int:
    from bmocap_jax.viz.render import render_motions

    if args.titles is not None and len(args.titles) != len(args.motions):
        raise ConfigError(f"{len(args.titles)} titles for {len(args.motions)} motions")
    motions = [load_joints_any(p) for p in args.motions]
    titles = args.titles or [p.stem for p in args.motions]
    out = render_motions(
        motions,
        args.out,
        titles=titles,
        caption=args.caption,
        fps=args.fps,
        stride=args.stride,
        dpi=args.dpi,
    )
    frames = len(range(0, max(m.shape[0] for m in motions), args.stride))
    print(
        f"wrote {out}: {len(motions)} motion(s), {frames} frames at {args.fps / args.stride:g} fps"
    )
    return 0
