"""Physical plausibility of joint motions (beyond the paper): foot skating, ground penetration,
floating, for joints (B, T, 22, 3) in metres (Y up) with a frame mask; pure jnp, jit-compatible.
Contact rules and thresholds: docs/evaluation.md ("Physical plausibility").
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.data.sources import pad_clips
from bmocap_jax.skeleton import topology as topo

Array = jax.Array

FOOT_JOINTS = topo.FOOT_JOINTS  # (7, 10, 8, 11)
HEIGHT_THRESHOLD = 0.05  # metres above the floor
SPEED_THRESHOLD = 0.5  # metres per second, horizontal
CONTACT_RULES = ("height", "humanml3d")


def _frame_mask(joints: Array, mask: Array | None) -> Array:
    if mask is None:
        return jnp.ones(joints.shape[:-2], bool)
    return jnp.asarray(mask, bool)


def foot_contact_steps(
    joints: Array,
    contact: str = "height",
    floor: float = 0.0,
    height_threshold: float = HEIGHT_THRESHOLD,
    velocity_threshold: float = topo.FOOT_CONTACT_THRESHOLD,
) -> Array:
    """(..., T, 22, 3) -> (..., T-1, 4) bool: which foot-joint steps t -> t+1 are in contact."""
    feet = joints[..., list(FOOT_JOINTS), :]
    if contact == "height":
        low = feet[..., 1] - floor < height_threshold  # (..., T, 4)
        return low[..., 1:, :] & low[..., :-1, :]
    if contact == "humanml3d":
        step = jnp.sum((feet[..., 1:, :, :] - feet[..., :-1, :, :]) ** 2, axis=-1)
        return step < velocity_threshold
    raise ValueError(f"contact must be one of {CONTACT_RULES}, got {contact!r}")


def horizontal_foot_speed(joints: Array, fps: float = topo.FPS) -> Array:
    """(..., T, 22, 3) -> (..., T-1, 4) horizontal speed of the foot joints in m/s."""
    feet = joints[..., list(FOOT_JOINTS), :]
    step = feet[..., 1:, :, :] - feet[..., :-1, :, :]
    return jnp.linalg.norm(step[..., jnp.array([0, 2])], axis=-1) * fps


@functools.partial(jax.jit, static_argnames=("contact",))
def foot_skating(
    joints: Array,
    mask: Array | None = None,
    contact: str = "height",
    floor: float = 0.0,
    height_threshold: float = HEIGHT_THRESHOLD,
    speed_threshold: float = SPEED_THRESHOLD,
    fps: float = topo.FPS,
) -> dict[str, Array]:
    """Per clip (B,): skating ratio, mean contact slide speed (m/s) and number of contact steps.

    joints (B, T, 22, 3), mask (B, T). A step counts only when both its frames are valid.
    """
    m = _frame_mask(joints, mask)
    step_valid = (m[..., 1:] & m[..., :-1])[..., None]  # (B, T-1, 1)
    in_contact = foot_contact_steps(joints, contact, floor, height_threshold) & step_valid
    speed = horizontal_foot_speed(joints, fps)
    skating = in_contact & (speed > speed_threshold)
    n_contact = jnp.sum(in_contact, axis=(-2, -1))
    denom = jnp.maximum(n_contact, 1)
    return {
        "foot_skating": jnp.sum(skating, axis=(-2, -1)) / denom,
        "contact_slide_speed": jnp.sum(jnp.where(in_contact, speed, 0.0), axis=(-2, -1)) / denom,
        "contact_steps": n_contact,
    }


@jax.jit
def ground_contact_errors(
    joints: Array, mask: Array | None = None, floor: float = 0.0, float_tolerance: float = 0.0
) -> dict[str, Array]:
    """Per clip (B,): mean ground penetration and floating in metres over the valid frames."""
    m = _frame_mask(joints, mask).astype(jnp.float32)
    lowest = jnp.min(joints[..., 1], axis=-1)  # (B, T)
    penetration = jnp.maximum(floor - lowest, 0.0)
    floating = jnp.maximum(lowest - floor - float_tolerance, 0.0)
    count = jnp.maximum(jnp.sum(m, axis=-1), 1.0)
    return {
        "penetration": jnp.sum(penetration * m, axis=-1) / count,
        "max_penetration": jnp.max(penetration * m, axis=-1),
        "floating": jnp.sum(floating * m, axis=-1) / count,
    }


def physics_metrics(
    joints: Array,
    mask: Array | None = None,
    contact: str = "height",
    floor: float = 0.0,
    height_threshold: float = HEIGHT_THRESHOLD,
    speed_threshold: float = SPEED_THRESHOLD,
    float_tolerance: float = 0.0,
    fps: float = topo.FPS,
) -> dict[str, Array]:
    """All per-clip measures (B,) for joints (B, T, 22, 3) (a single clip (T, 22, 3) is
    accepted)."""
    joints = jnp.asarray(joints, jnp.float32)
    if joints.ndim == 3:
        joints = joints[None]
        mask = None if mask is None else jnp.asarray(mask)[None]
    out = foot_skating(joints, mask, contact, floor, height_threshold, speed_threshold, fps)
    out.update(ground_contact_errors(joints, mask, floor, float_tolerance))
    return out


def summarize(per_clip: dict[str, Array]) -> dict[str, float]:
    """Averages over clips; foot skating is also given pooled over all contact steps."""
    out = {k: float(jnp.mean(v)) for k, v in per_clip.items() if k != "contact_steps"}
    steps = per_clip.get("contact_steps")
    if steps is not None:
        total = jnp.sum(steps)
        out["foot_skating_pooled"] = float(
            jnp.sum(per_clip["foot_skating"] * steps) / jnp.maximum(total, 1)
        )
        out["contact_steps"] = int(total)
    return out


COMPARED = ("foot_skating", "foot_skating_pooled", "contact_slide_speed", "penetration",
            "max_penetration", "floating")
CLIP_BATCH = 64  # clips per call of `clip_set_metrics` (padded: few compiled shapes)


def clip_set_metrics(clips, floor: float = 0.0, fps: float = topo.FPS) -> dict[str, float]:
    """`summarize`d measures of a list of (T_i, 22, 3) clips of any lengths (height contact rule).

    Clips are padded to a multiple of 64 frames and batched CLIP_BATCH at a time with a mask.
    """
    clips = [np.asarray(c, np.float32) for c in clips if len(c) >= 2]
    if not clips:
        return {}
    length = -(-max(len(c) for c in clips) // 64) * 64
    parts: dict[str, list] = {}
    empty = np.zeros((0, topo.NUM_JOINTS, 3), np.float32)
    for start in range(0, len(clips), CLIP_BATCH):
        chunk = clips[start : start + CLIP_BATCH]
        joints, mask = pad_clips(chunk + [empty] * (CLIP_BATCH - len(chunk)), length=length)
        out = physics_metrics(joints, mask, floor=floor, fps=fps)
        for k, v in out.items():
            parts.setdefault(k, []).append(np.asarray(v)[: len(chunk)])
    return summarize({k: jnp.asarray(np.concatenate(v)) for k, v in parts.items()})


def compare_sets(real: dict[str, float], synthetic: dict[str, float]) -> dict[str, dict]:
    """Per measure of COMPARED: {"real", "synthetic", "ratio"} (ratio = synthetic / real; None
    where the real value is 0)."""
    out = {}
    for k in COMPARED:
        if k in real and k in synthetic:
            r, s = float(real[k]), float(synthetic[k])
            out[k] = {"real": r, "synthetic": s, "ratio": s / r if r > 0 else None}
    return out


def format_comparison(table: dict[str, dict], target: float = 1.5) -> str:
    """The comparison as a Markdown table, with whether synthetic <= target x real."""
    lines = ["| measure | real | synthetic | synthetic / real | within "
             f"{target:g}x |", "|---|---:|---:|---:|---|"]
    for k, row in table.items():
        ratio = row["ratio"]
        ok = row["synthetic"] <= target * row["real"]
        shown = "n/a" if ratio is None else f"{ratio:.2f}"
        lines.append(f"| {k} | {row['real']:.4f} | {row['synthetic']:.4f} | {shown} | "
                     f"{'yes' if ok else 'no'} |")
    return "\n".join(lines) + "\n"
