"""Per-bone direction coverage of a synthetic set against a real one (JS divergence, total
variation, expansion over 3-degree theta-phi bins) and Fig. 3-style density figures; no file IO.
See docs/synthesis.md#coverage-statistics.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.skeleton import bones
from bmocap_jax.skeleton import topology as topo

Array = jax.Array
BONE_NAMES: tuple[str, ...] = tuple(topo.bone_name(c) for _, c in topo.BONES)
DEFAULT_FIGURE_BONES: tuple[str, ...] = ("right_elbow->right_wrist", "left_elbow->left_wrist")


@jax.jit
def _histogram_chunk(joints: Array, mask: Array, spec: bones.FrameSpec) -> Array:
    return bones.bone_histograms(joints, spec, mask)


def bone_histograms(joints, spec: bones.FrameSpec, chunk: int = 8192) -> np.ndarray:
    """(N, 22, 3) poses -> (21, 121, 61) int64 direction counts (chunked, fixed chunk shape)."""
    joints = np.asarray(joints, np.float32).reshape(-1, topo.NUM_JOINTS, 3)
    total = np.zeros((len(topo.BONES), bones.NUM_THETA_BINS, bones.NUM_PHI_BINS), np.int64)
    size = min(chunk, max(1, joints.shape[0]))
    for start in range(0, joints.shape[0], size):
        part = joints[start : start + size]
        n = part.shape[0]
        mask = np.arange(size) < n
        if n < size:
            part = np.concatenate([part, np.broadcast_to(part[:1], (size - n,) + part.shape[1:])])
        total += np.asarray(_histogram_chunk(part, mask, spec), np.int64)
    return total


def rarity_table(real_hist) -> np.ndarray:
    """(21, 121, 61) real direction counts -> (21, 121 * 61) float32 rarity per bin:
    1 / (1 + c / c_mean), c_mean the bone's mean count over its occupied bins. An empty bin has
    rarity 1, a bin of average density 0.5, a dense bin near 0 (scale-free in the data size)."""
    counts = np.asarray(real_hist, np.float64).reshape(len(topo.BONES), -1)
    occupied = np.maximum((counts > 0).sum(1, keepdims=True), 1)
    mean = np.maximum(counts.sum(1, keepdims=True) / occupied, 1e-12)
    return (1.0 / (1.0 + counts / mean)).astype(np.float32)


def pose_weight(joints: Array, rarity: Array, spec: bones.FrameSpec, power) -> Array:
    """(..., 22, 3) poses -> (...,) selection weights (mean rarity of their 21 bone bins) ** power
    (pure jnp; a bone with a non-finite direction counts as rarity 1)."""
    flat = bones.direction_bins(bones.coverage_directions(joints, spec))  # (..., 21)
    bone = jnp.arange(flat.shape[-1])
    r = jnp.asarray(rarity)[bone, jnp.maximum(flat, 0)]
    r = jnp.where(flat >= 0, r, 1.0)
    return jnp.mean(r, axis=-1) ** power


def _normalise(h: np.ndarray) -> np.ndarray:
    h = np.asarray(h, np.float64)
    s = h.sum()
    return h / s if s > 0 else np.full_like(h, np.nan)


def _kl(p: np.ndarray, m: np.ndarray) -> float:
    nz = p > 0
    return float(np.sum(p[nz] * np.log(p[nz] / m[nz])))


def js_divergence(p_counts, q_counts) -> float:
    """JS(P || Q), natural log, of two histograms (counts or probabilities)."""
    p, q = _normalise(p_counts), _normalise(q_counts)
    m = 0.5 * (p + q)
    return 0.5 * _kl(p, m) + 0.5 * _kl(q, m)


def total_variation(p_counts, q_counts) -> float:
    """0.5 * sum |P - Q| of the normalised histograms."""
    return float(0.5 * np.abs(_normalise(p_counts) - _normalise(q_counts)).sum())


def expansion(aug_counts, orig_counts) -> float:
    """|cells reached only by the augmented set| / max(|cells of the original|, 1)."""
    aug, orig = np.asarray(aug_counts) > 0, np.asarray(orig_counts) > 0
    return float(np.sum(aug & ~orig)) / max(int(np.sum(orig)), 1)


@dataclasses.dataclass(frozen=True)
class CoverageTable:
    """Per-bone statistics (fractions, not percent) and the mean row."""

    bones: tuple[str, ...]
    js: np.ndarray
    tv: np.ndarray
    expansion: np.ndarray
    real_frames: int
    synthetic_frames: int

    @property
    def mean(self) -> dict[str, float]:
        return {
            "js": float(self.js.mean()),
            "tv": float(self.tv.mean()),
            "expansion": float(self.expansion.mean()),
        }

    def rows(self) -> list[tuple[int, str, float, float, float]]:
        """(number, bone, JS, TV, expansion) per bone, numbered from 1 as the paper's table."""
        return [
            (i + 1, b, float(j), float(t), float(e))
            for i, (b, j, t, e) in enumerate(zip(self.bones, self.js, self.tv, self.expansion))
        ]


def coverage_table(real_hist: np.ndarray, synthetic_hist: np.ndarray) -> CoverageTable:
    """Statistics of (21, 121, 61) histograms: synthetic = P (augmented), real = Q (original)."""
    js = np.array([js_divergence(s, r) for s, r in zip(synthetic_hist, real_hist)])
    tv = np.array([total_variation(s, r) for s, r in zip(synthetic_hist, real_hist)])
    ex = np.array([expansion(s, r) for s, r in zip(synthetic_hist, real_hist)])
    return CoverageTable(
        BONE_NAMES, js, tv, ex, int(real_hist[0].sum()), int(synthetic_hist[0].sum())
    )


def bone_index(name: str) -> int:
    """Index into the 21 bones of 'parent->child' or a child joint name ('right_wrist')."""
    if name in BONE_NAMES:
        return BONE_NAMES.index(name)
    if name in topo.JOINT_INDEX and topo.JOINT_INDEX[name] > 0:
        return topo.JOINT_INDEX[name] - 1
    raise KeyError(
        f"unknown bone {name!r}; use 'parent->child' ({', '.join(BONE_NAMES[:2])}, ...) "
        "or a child joint name"
    )


def hdr_threshold(prob: np.ndarray, mass: float) -> float:
    """Smallest density level whose superlevel set holds at least `mass` of the probability."""
    flat = np.sort(np.asarray(prob, np.float64).ravel())[::-1]
    if flat.sum() <= 0:
        return float("nan")
    cum = np.cumsum(flat) / flat.sum()
    return float(flat[min(np.searchsorted(cum, mass), flat.size - 1)])


def smooth_density(prob: np.ndarray, sigma_bins: float) -> np.ndarray:
    """Gaussian-smoothed (121, 61) density for display (theta wraps around), renormalised."""
    from scipy.ndimage import gaussian_filter

    p = np.nan_to_num(np.asarray(prob, np.float64))
    if sigma_bins > 0:
        p = gaussian_filter(p, sigma=sigma_bins, mode=("wrap", "nearest"))
    s = p.sum()
    return p / s if s > 0 else p


def density_figure(real_hist: np.ndarray, synthetic_hist: np.ndarray, bone: str,
                   labels: tuple[str, str] = ("HumanML3D", "Synthetic"), sigma_bins: float = 1.5):
    """A matplotlib Figure like the paper's Fig. 3 for one bone: two (theta, phi) density panels
    (real left, synthetic right) with 50% (solid) and 90% (dashed) highest-density contours.

    real_hist / synthetic_hist: (21, 121, 61) histograms or that bone's (121, 61) one. The
    display and the contours use the histogram smoothed by a Gaussian of `sigma_bins` bins
    (0: raw); the statistics never do.
    """
    from matplotlib.figure import Figure

    k = bone_index(bone)
    pair = [
        np.asarray(h[k] if np.ndim(h) == 3 else h, np.float64) for h in (real_hist, synthetic_hist)
    ]
    fig = Figure(figsize=(10, 3.6), constrained_layout=True)
    axes = fig.subplots(1, 2, sharey=True)
    theta = -180.0 + bones.BIN_DEG * (np.arange(bones.NUM_THETA_BINS) + 0.5)
    phi = -90.0 + bones.BIN_DEG * (np.arange(bones.NUM_PHI_BINS) + 0.5)
    for ax, h, label in zip(axes, pair, labels):
        p = smooth_density(_normalise(h), sigma_bins)
        shown = np.where(p > 1e-6, p, np.nan)
        ax.imshow(
            shown.T,
            origin="lower",
            aspect="auto",
            cmap="magma_r",
            extent=(-180.0, 183.0, -90.0, 93.0),
        )
        for mass, style in ((0.9, "dashed"), (0.5, "solid")):
            level = hdr_threshold(p, mass)
            if np.isfinite(level) and p.max() > level > 0:
                ax.contour(
                    theta,
                    phi,
                    p.T,
                    levels=[level],
                    colors="tab:blue",
                    linestyles=style,
                    linewidths=1.2,
                )
        ax.set_title(f"{label} ({int(h.sum())} frames)")
        ax.set_xlabel("theta (deg)")
        ax.set_xlim(-180, 180)
        ax.set_ylim(-90, 90)
    axes[0].set_ylabel("phi (deg)")
    fig.suptitle(
        f"{BONE_NAMES[k]}: direction density (solid: 50%, dashed: 90% highest-density region)"
    )
    return fig


def format_markdown(table: CoverageTable, title: str = "Per-bone coverage") -> str:
    """The table as Markdown, percentages with two decimals, and a mean row."""
    lines = [
        f"# {title}",
        "",
        f"Real frames: {table.real_frames}; synthetic frames: {table.synthetic_frames}.",
        "",
        "| # | Bone | JS div. | L1 TV | Expansion |",
        "|---|---|---|---|---|",
    ]
    for i, b, j, t, e in table.rows():
        lines.append(f"| {i} | {b} | {100 * j:.2f}% | {100 * t:.2f}% | {100 * e:.2f}% |")
    m = table.mean
    lines.append(
        f"| | **Mean** | **{100 * m['js']:.2f}%** | **{100 * m['tv']:.2f}%** | "
        f"**{100 * m['expansion']:.2f}%** |"
    )
    return "\n".join(lines) + "\n"


def format_csv(table: CoverageTable) -> str:
    """index,bone,js,tv,expansion (fractions), then a 'mean' row."""
    lines = ["index,bone,js,tv,expansion"]
    for i, b, j, t, e in table.rows():
        lines.append(f"{i},{b},{j:.6f},{t:.6f},{e:.6f}")
    m = table.mean
    lines.append(f"mean,mean,{m['js']:.6f},{m['tv']:.6f},{m['expansion']:.6f}")
    return "\n".join(lines) + "\n"
