"""Render stage: motion files (features, joints or BVH) side by side as one animation."""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from pathlib import Path

from bmocap_jax.data import bvh
from bmocap_jax.data.bvh.limits import positive_finite
from bmocap_jax.errors import ConfigError
from bmocap_jax.viz.render import render_motions

PANEL_INCHES = 3.0  # side of one motion's panel
CAPTION_INCHES = 0.35  # added to the height by a caption (as viz.render.build_figure does)
# The GIF writer holds every frame in memory (one byte per pixel): bound frames x pixels.
MAX_PIXELS = 1_000_000_000


def animation_pixels(num_frames: int, num_motions: int, dpi: int, caption: bool) -> int:
    """Pixels of all frames of the animation `render_files` writes (its memory in bytes)."""
    width = round(PANEL_INCHES * num_motions * dpi)
    height = round((PANEL_INCHES + (CAPTION_INCHES if caption else 0.0)) * dpi)
    return num_frames * width * height


def _positive_int(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ConfigError(f"{name} must be a whole number >= 1, got {value!r}")
    return int(value)


def render_files(
    paths: Sequence[Path],
    out: Path,
    titles: Sequence[str] | None = None,
    caption: str | None = None,
    fps: float = 20.0,
    stride: int = 1,
    dpi: int = 80,
    *,
    limits: bvh.BvhLimits | None = None,
    max_pixels: int = MAX_PIXELS,
) -> dict:
    """Load each file (`data.bvh.load_joints_any`) and write OUT (.gif, or .mp4 with ffmpeg).

    `limits` bounds each BVH file (`data.bvh.BvhLimits`); `max_pixels` bounds frames x width x
    height of the animation, checked before drawing (ConfigError naming the remedies).
    """
    fps = positive_finite(fps, "fps")
    stride = _positive_int(stride, "stride")
    dpi = _positive_int(dpi, "dpi")
    max_pixels = _positive_int(max_pixels, "max_pixels")
    if titles is not None and len(titles) != len(paths):
        raise ConfigError(f"{len(titles)} titles for {len(paths)} motions")
    motions = [bvh.load_joints_any(p, limits=limits) for p in paths]
    frames = len(range(0, max(m.shape[0] for m in motions), stride)) if motions else 0
    pixels = animation_pixels(frames, len(motions), dpi, bool(caption))
    if pixels > max_pixels:
        raise ConfigError(
            f"{out}: {frames} frames of {len(motions)} panel(s) at dpi {dpi} are {pixels:.3g} "
            f"pixels, more than the limit max_pixels = {max_pixels} (use a larger --stride or a "
            "lower --dpi, or raise --max-pixels)"
        )
    written = render_motions(
        motions,
        out,
        titles=list(titles or [p.stem for p in paths]),
        caption=caption,
        fps=fps,
        stride=stride,
        dpi=dpi,
        panel_size=PANEL_INCHES,
    )
    return {"out": written, "motions": len(motions), "frames": frames}
