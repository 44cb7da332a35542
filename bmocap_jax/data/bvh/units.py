"""Length units and up axis of BVH motion: detection and conversion to metres, +Y up."""

from __future__ import annotations

import math
import re

import jax.numpy as jnp
import numpy as np

from bmocap_jax.data.bvh.format import AXIS_LETTERS, Bvh
from bmocap_jax.errors import DataError
from bmocap_jax.skeleton import rotations as rot
from bmocap_jax.skeleton import topology as topo

# Metres per file unit. CMU ASF units: 1 unit = (1/0.45) inch.
UNITS: dict[str, float] = {
    "m": 1.0,
    "cm": 0.01,
    "mm": 0.001,
    "inch": 0.0254,
    "cmu": 0.0254 / 0.45,
}
TYPICAL_LEG_M = 0.85  # thigh + shin of an adult, used to guess the unit


def leg_length(joints: np.ndarray) -> float:
    """Mean thigh + shin length of 22 HumanML3D joints (22, 3), in their units."""
    idx = topo.JOINT_INDEX
    out = []
    for side in ("left", "right"):
        hip, knee, ankle = (joints[idx[f"{side}_{p}"]] for p in ("hip", "knee", "ankle"))
        out.append(np.linalg.norm(knee - hip) + np.linalg.norm(ankle - knee))
    return float(np.mean(out))


def resolve_units(units: str | float, leg_length: float) -> tuple[str, float, bool]:
    """(name, metres per unit, guessed?) from 'auto', a UNITS name or a number.

    'auto' picks the unit that makes the leg (thigh + shin) closest to 0.85 m, on a log scale.
    """
    if isinstance(units, (int, float)) and not isinstance(units, bool):
        if not units > 0:
            raise DataError(f"units must be positive metres per unit, got {units}")
        return f"{units:g} m", float(units), False
    if units == "auto":
        name = min(
            UNITS, key=lambda u: abs(math.log(max(leg_length, 1e-12) * UNITS[u] / TYPICAL_LEG_M))
        )
        return name, UNITS[name], True
    if units not in UNITS:
        raise DataError(f"unknown units {units!r}; use auto, {', '.join(UNITS)} or metres per unit")
    return units, UNITS[units], False


_UP_ROTATIONS = {  # axis + sign -> (rotation axis, angle) taking it onto +Y
    "+y": ((1.0, 0.0, 0.0), 0.0),
    "-y": ((1.0, 0.0, 0.0), math.pi),
    "+z": ((1.0, 0.0, 0.0), -math.pi / 2),
    "-z": ((1.0, 0.0, 0.0), math.pi / 2),
    "+x": ((0.0, 0.0, 1.0), math.pi / 2),
    "-x": ((0.0, 0.0, 1.0), -math.pi / 2),
}
UP_AXES = tuple(_UP_ROTATIONS)
_UNIT_HINT = re.compile(r"units?\s*[:=]\s*([A-Za-z]+)", re.IGNORECASE)
_UNIT_WORDS = {
    "m": "m",
    "meter": "m",
    "meters": "m",
    "metre": "m",
    "metres": "m",
    "cm": "cm",
    "centimeter": "cm",
    "centimeters": "cm",
    "mm": "mm",
    "inch": "inch",
    "inches": "inch",
    "in": "inch",
    "cmu": "cmu",
    "asf": "cmu",
}


def header_units(bvh: Bvh) -> str | None:
    """A unit named in a header comment such as '# units: cm' (not standard, but common)."""
    for comment in bvh.comments:
        match = _UNIT_HINT.search(comment)
        if match and match.group(1).lower() in _UNIT_WORDS:
            return _UNIT_WORDS[match.group(1).lower()]
    return None


def detect_up(joints: np.ndarray) -> str:
    """'+y', '-z', ...: the axis along which the head sits above the ankles, on average."""
    idx = topo.JOINT_INDEX
    feet = 0.5 * (joints[:, idx["left_ankle"]] + joints[:, idx["right_ankle"]])
    v = (joints[:, idx["head"]] - feet).mean(axis=0)
    axis = int(np.argmax(np.abs(v)))
    return ("+" if v[axis] >= 0 else "-") + AXIS_LETTERS[axis]


def up_matrix(up: str) -> np.ndarray:
    """Proper rotation (3, 3) taking the given up axis onto +Y."""
    if up not in _UP_ROTATIONS:
        raise DataError(f"up axis must be auto or one of {', '.join(_UP_ROTATIONS)}, got {up!r}")
    axis, angle = _UP_ROTATIONS[up]
    q = rot.quat_about_axis(jnp.asarray(axis, jnp.float32), jnp.float32(angle))
    return np.round(np.asarray(rot.quat_to_matrix(q), np.float64), 6)


def facing_warning(joints: np.ndarray) -> str | None:
    """A warning when the feet point backwards relative to the left/right labels (mirrored data)."""
    idx = topo.JOINT_INDEX
    across = (joints[:, idx["right_hip"]] - joints[:, idx["left_hip"]]) + (
        joints[:, idx["right_shoulder"]] - joints[:, idx["left_shoulder"]]
    )
    forward = np.cross(np.array([0.0, 1.0, 0.0]), across)
    toes = 0.5 * (
        (joints[:, idx["left_foot"]] - joints[:, idx["left_ankle"]])
        + (joints[:, idx["right_foot"]] - joints[:, idx["right_ankle"]])
    )
    toes[:, 1] = 0.0
    score = float(np.mean(np.sum(forward * toes, axis=-1)))
    if score < 0:
        return (
            "the feet point backwards relative to the left/right joint labels: the file may be "
            "mirrored (left-handed) or its left and right joints swapped"
        )
    return None
