"""Stick-figure animations of HumanML3D-skeleton motions, headless (matplotlib Agg, no pyplot):
`build_figure` and `plot_pose` build figures, `render_motions` and `render_frame` write files.
Axes, camera and colours: docs/representation.md#rendering.
"""

from __future__ import annotations

import dataclasses
import io
import os
import shutil
import textwrap
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib import animation
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image

from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.fileio import atomic_path
from bmocap_jax.skeleton import topology as topo

CHAIN_COLORS = ("#1f5fbf", "#d03030", "#202020", "#1f5fbf", "#d03030")  # per KINEMATIC_CHAINS entry
TRACE_COLOR = "#808080"
GRID_COLOR = "#d8d8d8"
VIEW_ELEV, VIEW_AZIM = 15.0, -70.0
FORMATS = (".gif", ".mp4")


def to_plot(points: np.ndarray) -> np.ndarray:
    """Data (x, y, z) with Y up -> matplotlib (x, -z, y) with Z up (a rotation, not a mirror)."""
    points = np.asarray(points)
    return np.stack([points[..., 0], -points[..., 2], points[..., 1]], axis=-1)


def _check_motion(motion: np.ndarray, i: int) -> np.ndarray:
    motion = np.asarray(motion, np.float64)
    if motion.ndim != 3 or motion.shape[1:] != (topo.NUM_JOINTS, 3) or motion.shape[0] < 1:
        raise DataError(
            f"motion {i}: shape {motion.shape}, expected joints (T, {topo.NUM_JOINTS}, 3)"
        )
    if not np.isfinite(motion).all():
        raise DataError(f"motion {i}: non-finite joint positions")
    return motion


def _new_axes(
    fig: Figure,
    rows: int,
    cols: int,
    index: int,
    view: tuple[float, float] = (VIEW_ELEV, VIEW_AZIM),
):
    ax = fig.add_subplot(rows, cols, index, projection="3d")
    ax.view_init(elev=view[0], azim=view[1])
    ax.set_box_aspect((1.0, 1.0, 1.0), zoom=1.45)
    ax.set_axis_off()
    return ax


def view_half_size(motions: Sequence[np.ndarray]) -> float:
    """Half the side of the view cube, shared by all panels: 0.6 x the tallest body height."""
    heights = [float(m[..., 1].max() - min(0.0, m[..., 1].min())) for m in motions]
    return 0.6 * max(max(heights), 0.5)


def camera_centres(motion: np.ndarray, half: float) -> np.ndarray:
    """(T, 2) ground centre of the view per frame, in plot coordinates.

    A motion whose whole extent fits in the view gets a fixed centre; a longer one is followed:
    the centre tracks the root's ground position, smoothed over about one second.
    """
    p = to_plot(motion)
    lo, hi = p.reshape(-1, 3).min(axis=0), p.reshape(-1, 3).max(axis=0)
    if np.all(hi[:2] - lo[:2] <= 2.0 * half * 0.9):
        return np.broadcast_to(0.5 * (lo[:2] + hi[:2]), (motion.shape[0], 2)).copy()
    root = p[:, 0, :2]
    k = min(21, motion.shape[0])
    kernel = np.ones(k) / k
    padded = np.concatenate([np.repeat(root[:1], k // 2, 0), root, np.repeat(root[-1:], k // 2, 0)])
    return np.stack(
        [np.convolve(padded[:, i], kernel, mode="valid")[: motion.shape[0]] for i in range(2)],
        axis=1,
    )


def _grid_step(half: float) -> float:
    return 0.25 if half < 1.5 else 0.5


def _grid_lines(centre: np.ndarray, half: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Floor grid lines at fixed world positions (multiples of step), cut to the view square, as
    one polyline (x, y) with NaN breaks between lines: one artist to draw, not one per line."""
    lo, hi = centre - half, centre + half
    xs, ys = [], []
    for v in np.arange(np.ceil(lo[0] / step) * step, hi[0] + 1e-9, step):
        xs += [v, v, np.nan]
        ys += [lo[1], hi[1], np.nan]
    for v in np.arange(np.ceil(lo[1] / step) * step, hi[1] + 1e-9, step):
        xs += [lo[0], hi[0], np.nan]
        ys += [v, v, np.nan]
    return np.asarray(xs, np.float64), np.asarray(ys, np.float64)


def _inside(points: np.ndarray, centre: np.ndarray, half: float) -> np.ndarray:
    """Ground points (N, 2) with those outside the view square set to NaN (line breaks)."""
    out = points.astype(np.float64, copy=True)
    outside = np.any(np.abs(out - centre) > half, axis=-1)
    out[outside] = np.nan
    return out


def _set_view(ax, centre: np.ndarray, half: float, floor: float) -> None:
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(floor - 0.1 * half, floor + 1.9 * half)


def plot_pose(
    joints: np.ndarray,
    ax=None,
    *,
    linewidth: float = 2.5,
    grid: bool = True,
    title: str | None = None,
):
    """Draw one pose (22, 3) on a 3D axes (a new Figure's when `ax` is None); returns the axes."""
    pose = _check_motion(np.asarray(joints)[None], 0)
    if ax is None:
        fig = Figure(figsize=(3.2, 3.2), dpi=96)
        FigureCanvasAgg(fig)
        ax = _new_axes(fig, 1, 1, 1)
    half = view_half_size([pose])
    floor = min(0.0, float(pose[..., 1].min()))
    centre = camera_centres(pose, half)[0]
    if grid:
        x, y = _grid_lines(centre, half, _grid_step(half))
        ax.plot(x, y, np.full(len(x), floor), color=GRID_COLOR, linewidth=0.6, zorder=0)
    p = to_plot(pose[0])
    for chain, color in zip(topo.KINEMATIC_CHAINS, CHAIN_COLORS):
        ax.plot(
            p[list(chain), 0],
            p[list(chain), 1],
            p[list(chain), 2],
            color=color,
            linewidth=linewidth,
        )
    _set_view(ax, centre, half, floor)
    if title:
        ax.set_title(title, fontsize=9)
    return ax


def contact_sheet(
    motions: dict[str, np.ndarray], cols: int = 5, *, linewidth: float = 1.2, dpi: int = 60
) -> Figure:
    """One row per named motion (T, 22, 3): `cols` poses evenly spaced in time, titled by name on
    the row's first pose. Returns the Figure (nothing written)."""
    names = list(motions)
    fig = Figure(figsize=(2.2 * cols, 2.4 * len(names)), dpi=dpi)
    FigureCanvasAgg(fig)
    for r, name in enumerate(names):
        motion = _check_motion(motions[name], r)
        for c in range(cols):
            ax = _new_axes(fig, len(names), cols, r * cols + c + 1)
            frame = motion[int(c * (len(motion) - 1) / max(cols - 1, 1))]
            plot_pose(frame, ax, linewidth=linewidth, grid=False, title=name if c == 0 else None)
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.0, top=0.97, wspace=0.0, hspace=0.1)
    return fig


@dataclasses.dataclass
class _Panel:
    ax: object
    motion: np.ndarray
    root: np.ndarray  # (T, 2) ground track in plot coordinates
    centres: np.ndarray  # (T, 2) view centre per frame
    floor: float
    bones: list
    trace: object  # the whole track, faint
    trail: object  # the track so far
    grid: object  # every floor grid line, one polyline
    follows: bool


@dataclasses.dataclass
class MotionFigure:
    """A figure with one panel per motion; `update(frame)` poses every panel at that frame."""

    fig: Figure
    panels: list[_Panel]
    half: float
    num_frames: int

    @property
    def motions(self) -> list[np.ndarray]:
        return [p.motion for p in self.panels]

    def update(self, frame: int) -> list:
        artists = []
        for panel in self.panels:
            t = min(frame, panel.motion.shape[0] - 1)
            p = to_plot(panel.motion[t])
            for chain, line in zip(topo.KINEMATIC_CHAINS, panel.bones):
                line.set_data_3d(p[list(chain), 0], p[list(chain), 1], p[list(chain), 2])
            centre = panel.centres[t]
            trail = _inside(panel.root[: t + 1], centre, self.half)
            panel.trail.set_data_3d(trail[:, 0], trail[:, 1], np.full(len(trail), panel.floor))
            if panel.follows or frame == 0:
                trace = _inside(panel.root, centre, self.half)
                panel.trace.set_data_3d(trace[:, 0], trace[:, 1], np.full(len(trace), panel.floor))
                x, y = _grid_lines(centre, self.half, _grid_step(self.half))
                panel.grid.set_data_3d(x, y, np.full(len(x), panel.floor))
                _set_view(panel.ax, centre, self.half, panel.floor)
            artists += panel.bones + [panel.trail, panel.trace]
        return artists


def build_figure(
    motions: Sequence[np.ndarray],
    titles: Sequence[str] | None = None,
    caption: str | None = None,
    *,
    panel_size: float = 3.0,
    dpi: int = 80,
    linewidth: float = 2.5,
    view: tuple[float, float] = (VIEW_ELEV, VIEW_AZIM),
) -> MotionFigure:
    """Build (without writing anything) a side-by-side figure for motions [(T, 22, 3), ...].

    All panels share one scale, derived from the tallest body; each view is centred on its own
    motion, or follows its root when the motion travels further than the view. A ground grid,
    the whole root track (faint) and the track so far (darker) are drawn on the floor.
    `view` is (elevation, azimuth) in degrees.
    """
    if not motions:
        raise DataError("no motions to draw")
    motions = [_check_motion(m, i) for i, m in enumerate(motions)]
    if titles is not None and len(titles) != len(motions):
        raise DataError(f"{len(titles)} titles for {len(motions)} motions")
    n = len(motions)
    fig = Figure(figsize=(panel_size * n, panel_size + (0.35 if caption else 0.0)), dpi=dpi)
    FigureCanvasAgg(fig)
    half = view_half_size(motions)
    panels = []
    for i, motion in enumerate(motions):
        ax = _new_axes(fig, 1, n, i + 1, view)
        centres = camera_centres(motion, half)
        (grid,) = ax.plot([], [], [], color=GRID_COLOR, linewidth=0.6, zorder=0)
        (trace,) = ax.plot([], [], [], color=TRACE_COLOR, linewidth=0.8, alpha=0.4)
        (trail,) = ax.plot([], [], [], color=TRACE_COLOR, linewidth=1.6)
        bones = [
            ax.plot([], [], [], color=c, linewidth=linewidth, solid_capstyle="round")[0]
            for c in CHAIN_COLORS
        ]
        if titles is not None:
            ax.set_title(str(titles[i]), fontsize=9, pad=0)
        floor = min(0.0, float(motion[..., 1].min()))
        follows = not np.allclose(centres, centres[0])
        panels.append(
            _Panel(
                ax,
                motion,
                to_plot(motion[:, 0])[:, :2],
                centres,
                floor,
                bones,
                trace,
                trail,
                grid,
                follows,
            )
        )
    if caption:
        width = max(20, int(panel_size * n * 12))
        fig.suptitle(textwrap.fill(caption, width), fontsize=9, y=0.99)
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.0, top=0.88 if caption else 0.94, wspace=0.0)
    mf = MotionFigure(fig, panels, half, max(m.shape[0] for m in motions))
    mf.update(0)
    return mf


def _palette_image() -> Image.Image:
    """A fixed palette: white, then each drawing colour blended toward white in 9 steps."""
    base = [CHAIN_COLORS[0], CHAIN_COLORS[1], CHAIN_COLORS[2], TRACE_COLOR, GRID_COLOR, "#000000"]
    colours = [(255, 255, 255)]
    for hexcol in dict.fromkeys(base):
        rgb = np.array([int(hexcol[i : i + 2], 16) for i in (1, 3, 5)], np.float64)
        for w in np.linspace(1.0, 0.15, 9):
            colours.append(tuple(int(round(c)) for c in w * rgb + (1 - w) * 255.0))
    flat = [v for c in colours for v in c]
    pal = Image.new("P", (1, 1))
    pal.putpalette(flat + flat[-3:] * (256 - len(colours)))
    return pal


class CompactGifWriter(animation.PillowWriter):
    """PillowWriter storing frames in one fixed, undithered palette (small, stable GIFs).

    Stick figures use a handful of flat colours; mapping every frame onto shades of exactly
    those colours loses nothing visible and compresses several times better than dithering.
    """

    def setup(self, fig, outfile, dpi=None):
        super().setup(fig, outfile, dpi)
        self._images: list[Image.Image] = []
        self._palette = _palette_image()

    def grab_frame(self, **savefig_kwargs):
        buf = io.BytesIO()
        self.fig.savefig(buf, **{**savefig_kwargs, "format": "rgba", "dpi": self.dpi})
        width, height = self.frame_size
        rgb = Image.frombuffer(
            "RGBA", (width, height), buf.getbuffer(), "raw", "RGBA", 0, 1
        ).convert("RGB")
        self._images.append(rgb.quantize(palette=self._palette, dither=Image.Dither.NONE))

    def finish(self):
        self._images[0].save(
            self.outfile,
            format="GIF",
            save_all=True,
            append_images=self._images[1:],
            duration=int(round(1000 / self.fps)),
            loop=0,
        )


def ffmpeg_available() -> bool:
    return shutil.which("ffmpeg") is not None and animation.writers.is_available("ffmpeg")


def _writer(suffix: str, fps: float):
    if suffix == ".gif":
        return CompactGifWriter(fps=fps)
    if not ffmpeg_available():
        raise ConfigError(
            "writing MP4 needs ffmpeg on PATH, which was not found; write a .gif instead"
        )
    return animation.FFMpegWriter(fps=fps, codec="libx264", extra_args=["-pix_fmt", "yuv420p"])


def render_motions(
    motions: Sequence[np.ndarray],
    out_path: str | os.PathLike,
    titles: Sequence[str] | None = None,
    caption: str | None = None,
    fps: float = topo.FPS,
    *,
    stride: int = 1,
    dpi: int = 80,
    panel_size: float = 3.0,
) -> Path:
    """Animate motions side by side into OUT.gif or OUT.mp4, atomically; returns the path.

    `stride` keeps every n-th frame and plays at fps / stride, so the animation stays real time.
    Motions shorter than the longest hold their last pose.
    """
    out_path = Path(out_path)
    suffix = out_path.suffix.lower()
    if suffix not in FORMATS:
        raise ConfigError(f"{out_path}: output must end in .gif or .mp4")
    if stride < 1:
        raise ConfigError(f"stride must be >= 1, got {stride}")
    writer = _writer(suffix, fps / stride)
    mf = build_figure(motions, titles, caption, panel_size=panel_size, dpi=dpi)
    frames = list(range(0, mf.num_frames, stride))
    anim = animation.FuncAnimation(
        mf.fig, mf.update, frames=frames, blit=False, repeat=False, cache_frame_data=False
    )
    with atomic_path(out_path) as tmp:
        staged = tmp.with_name(tmp.name + suffix)  # writers pick the format from the suffix
        try:
            anim.save(str(staged), writer=writer, dpi=dpi)
            os.replace(staged, tmp)
        finally:
            if staged.exists():
                staged.unlink()
    return out_path


def render_frame(
    motions: Sequence[np.ndarray],
    out_path: str | os.PathLike,
    frame: int = 0,
    titles: Sequence[str] | None = None,
    caption: str | None = None,
    *,
    dpi: int = 96,
    panel_size: float = 3.0,
    view: tuple[float, float] = (VIEW_ELEV, VIEW_AZIM),
) -> Path:
    """Write one frame of the side-by-side figure as a PNG, atomically (`view`: elevation,
    azimuth)."""
    out_path = Path(out_path)
    mf = build_figure(motions, titles, caption, panel_size=panel_size, dpi=dpi, view=view)
    mf.update(frame)
    with atomic_path(out_path) as tmp:
        mf.fig.savefig(tmp, format="png", dpi=dpi)
    return out_path
