"""Coverage stage: per-bone direction coverage of a synthetic set against a real one, with its
table (Markdown, CSV) and Fig. 3-style density plots."""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bmocap_jax import fileio
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.errors import DataError
from bmocap_jax.synthesis import coverage as cov
from bmocap_jax.synthesis import prior as prior_lib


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
        raise DataError(
            f"{path}: shape {arr.shape}, expected (T, 22, 3), (N, 22, 3) or (N, T, 22, 3)"
        )
    if not np.issubdtype(arr.dtype, np.floating):
        raise DataError(f"{path}: dtype {arr.dtype}, expected floating point")
    frames = arr.reshape(-1, 22, 3)
    if frames.shape[0] == 0:
        raise DataError(f"{path}: no frames")
    if not np.isfinite(frames).all():
        raise DataError(f"{path}: non-finite joint coordinates")
    return frames.astype(np.float32), "1 file"


def write_coverage(
    real_path: Path, synthetic_path: Path, out: Path, bones: Sequence[str], prior
) -> dict:
    """OUT/coverage.md, coverage.csv and OUT/<bone>.png for each of `bones`; returns the table."""
    try:
        chosen = [cov.BONE_NAMES[cov.bone_index(b)] for b in bones]
    except KeyError as exc:
        raise DataError(str(exc.args[0])) from exc
    real, real_what = load_joint_set(real_path)
    syn, syn_what = load_joint_set(synthetic_path)
    real_hist = cov.bone_histograms(real, prior.frame_spec)
    syn_hist = cov.bone_histograms(syn, prior.frame_spec)
    table = cov.coverage_table(real_hist, syn_hist)
    note = (
        f"REAL: {real_path} ({real_what}); SYN: {synthetic_path} ({syn_what}). "
        f"Local frames from the {prior.name} prior"
        + (
            " (the built-in fallback, NOT Akhter & Black)."
            if prior.name == prior_lib.FALLBACK
            else "."
        )
    )
    md = cov.format_markdown(table).replace("\n\n", f"\n\n{note}\n\n", 1)
    fileio.write_text(out / "coverage.md", md)
    fileio.write_text(out / "coverage.csv", cov.format_csv(table))
    for bone in chosen:
        fig = cov.density_figure(
            real_hist,
            syn_hist,
            bone,
            labels=(f"Real: {real_path.name}", f"Synthetic: {synthetic_path.name}"),
        )
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=120)
        fileio.write_bytes(out / (bone.replace("->", "_to_") + ".png"), buf.getvalue())
    return {"table": table, "figures": len(chosen)}
