"""Headless visualisation: stick-figure animations (GIF/MP4) and pose plots with matplotlib."""

from bmocap_jax.viz.render import (
    MotionFigure,
    build_figure,
    plot_pose,
    render_frame,
    render_motions,
)

__all__ = ["MotionFigure", "build_figure", "plot_pose", "render_frame", "render_motions"]
