"""`bmocap coverage REAL SYN --out DIR`: per-bone direction coverage of SYN against REAL.

REAL and SYN are HumanML3D-layout folders (every clip in new_joints/ is read) or .npy joint
files ((T, 22, 3), (N, 22, 3) or (N, T, 22, 3)). Writes DIR/coverage.md and DIR/coverage.csv
(the per-bone table with a mean row) and DIR/<bone>.png for each chosen bone (default: right
and left elbow->wrist). The limb bones' local frames use the pose prior's helper vectors, so the
command takes the prior options of `bmocap prior check`.
"""

from __future__ import annotations

import argparse
import io as _io
from pathlib import Path

import numpy as np

from bmocap_jax.cli.prior import add_prior_arguments, load_prior
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import io
from bmocap_jax.errors import DataError
from bmocap_jax.synthesis import coverage as cov
from bmocap_jax.synthesis import prior as prior_lib


def register(sub: argparse._SubParsersAction) -> None:
    cmd = sub.add_parser("coverage", help="per-bone direction coverage (JS, TV, expansion) of SYN vs REAL")
    cmd.add_argument("real", type=Path, help="HumanML3D-layout folder or .npy joints (the original set)")
    cmd.add_argument("synthetic", type=Path, help="HumanML3D-layout folder or .npy joints (the augmented set)")
    cmd.add_argument("--out", type=Path, required=True, help="output folder")
    cmd.add_argument("--bones", nargs="+", default=list(cov.DEFAULT_FIGURE_BONES),
                     help="bones to plot: 'parent->child' names or child joint names (default: both forearms)")
    add_prior_arguments(cmd)
    cmd.set_defaults(func=run_coverage)


def load_joint_set(path: Path) -> tuple[np.ndarray, str]:
    """All frames of a folder's new_joints/ clips, or of a .npy file, as (F, 22, 3)."""
    if path.is_dir():
        ids = layout.available_ids(path, layout.JOINTS_DIR)
        if not ids:
            raise DataError(f"{path}: no clips in {layout.JOINTS_DIR}/")
        result = layout.load_clips(path, ids, features=False, joints=True)
        if not result.clips:
            raise DataError(f"{path}: no readable clips ({result.summary()})")
        if result.problems:
            print(f"warning: {path}: {result.summary()}")
        frames = np.concatenate([c.joints for c in result.clips])
        return frames, f"{len(result.clips)} clips"
    arr = layout.load_npy(path)
    if arr.ndim < 3 or arr.shape[-2:] != (22, 3) or arr.ndim > 4:
        raise DataError(f"{path}: shape {arr.shape}, expected (T, 22, 3), (N, 22, 3) or (N, T, 22, 3)")
    if not np.issubdtype(arr.dtype, np.floating):
        raise DataError(f"{path}: dtype {arr.dtype}, expected floating point")
    frames = arr.reshape(-1, 22, 3)
    if frames.shape[0] == 0:
        raise DataError(f"{path}: no frames")
    if not np.isfinite(frames).all():
        raise DataError(f"{path}: non-finite joint coordinates")
    return frames.astype(np.float32), "1 file"


def _png_name(bone: str) -> str:
    return bone.replace("->", "_to_") + ".png"


def run_coverage(args: argparse.Namespace) -> int:
    try:
        chosen = [cov.BONE_NAMES[cov.bone_index(b)] for b in args.bones]
    except KeyError as exc:
        raise DataError(str(exc.args[0])) from exc
    prior = load_prior(args)
    real, real_what = load_joint_set(args.real)
    syn, syn_what = load_joint_set(args.synthetic)
    spec = prior.frame_spec
    real_hist = cov.bone_histograms(real, spec)
    syn_hist = cov.bone_histograms(syn, spec)
    table = cov.coverage_table(real_hist, syn_hist)
    note = (f"REAL: {args.real} ({real_what}); SYN: {args.synthetic} ({syn_what}). "
            f"Local frames from the {prior.name} prior"
            + (" (the built-in fallback, NOT Akhter & Black)." if prior.name == prior_lib.FALLBACK else "."))
    md = cov.format_markdown(table).replace("\n\n", f"\n\n{note}\n\n", 1)
    io.write_text(args.out / "coverage.md", md)
    io.write_text(args.out / "coverage.csv", cov.format_csv(table))
    for bone in chosen:
        fig = cov.density_figure(real_hist, syn_hist, bone, labels=(f"Real: {args.real.name}", f"Synthetic: {args.synthetic.name}"))
        buf = _io.BytesIO()
        fig.savefig(buf, format="png", dpi=120)
        io.write_bytes(args.out / _png_name(bone), buf.getvalue())
    m = table.mean
    print(f"wrote {args.out}/coverage.md, coverage.csv and {len(chosen)} figures "
          f"({table.real_frames} real, {table.synthetic_frames} synthetic frames)")
    print(f"mean JS {100 * m['js']:.2f}%, TV {100 * m['tv']:.2f}%, expansion {100 * m['expansion']:.2f}%")
    return 0
