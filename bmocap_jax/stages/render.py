"""Render stage: motion files (features, joints or BVH) side by side as one animation."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from bmocap_jax.data import bvh
from bmocap_jax.errors import ConfigError
from bmocap_jax.viz.render import render_motions


def render_files(
    paths: Sequence[Path],
    out: Path,
    titles: Sequence[str] | None = None,
    caption: str | None = None,
    fps: float = 20.0,
    stride: int = 1,
    dpi: int = 80,
) -> dict:
    """Load each file (`data.bvh.load_joints_any`) and write OUT (.gif, or .mp4 with ffmpeg)."""
    if titles is not None and len(titles) != len(paths):
        raise ConfigError(f"{len(titles)} titles for {len(paths)} motions")
    motions = [bvh.load_joints_any(p) for p in paths]
    written = render_motions(
        motions,
        out,
        titles=list(titles or [p.stem for p in paths]),
        caption=caption,
        fps=fps,
        stride=stride,
        dpi=dpi,
    )
    frames = len(range(0, max(m.shape[0] for m in motions), stride))
    return {"out": written, "motions": len(motions), "frames": frames}
