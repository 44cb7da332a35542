"""BVH motion capture files in and out of the HumanML3D layout.

Reading (`read_bvh`, `parse_bvh`): the hierarchy (ROOT/JOINT/End Site, OFFSET, CHANNELS in any
order, position channels on any joint) and the MOTION block. BVH Euler channels are intrinsic in
the listed order and in degrees: ``Zrotation Xrotation Yrotation`` means R = Rz Rx Ry. Position
channels either replace the matching OFFSET component (``positions="replace"``: most exporters,
e.g. a MotionBuilder root whose channels hover around its OFFSET) or are added to it
(``"add"``: e.g. the iClone files whose root channels are small deltas); ``"auto"`` guesses per
file from the channel values and says so in the import report.

Importing (`import_bvh`): local rotations are resampled to 20 fps by SLERP (root and other
position channels linearly), forward kinematics gives joint positions, a joint map picks the 22
HumanML3D joints (built-in maps for the CMU and iClone/Character Creator skeletons, a name
heuristic, or a user JSON map; missing spine/neck/collar joints are placed on the source
chain), units become metres and the up axis +Y, and the HumanML3D codec gives the 263-dim
features (uniform skeleton, floor, origin, facing +Z) and ``new_joints = decode(features)``.

Exporting (`export_bvh`): joints (T, 22, 3) or features (T, 263) become a BVH on the HumanML3D
target skeleton. Rotations come from a hierarchical swing IK (each bone's minimal-arc rotation
in its parent's frame, the root frame built from hips and spine), made sign-continuous with
`rotations.qfix` and written as Euler angles filtered for continuity, so a body that turns
around does not flip. Re-importing gives the input joints back to well under 1 mm.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import re
from collections.abc import Mapping, Sequence
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.data import io
from bmocap_jax.errors import DataError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.skeleton import kinematics as kin
from bmocap_jax.skeleton import rotations as rot
from bmocap_jax.skeleton import topology as topo

TARGET_FPS = float(topo.FPS)

# Metres per file unit. CMU ASF units: 1 unit = (1/0.45) inch.
UNITS: dict[str, float] = {
    "m": 1.0,
    "cm": 0.01,
    "mm": 0.001,
    "inch": 0.0254,
    "cmu": 0.0254 / 0.45,
}
TYPICAL_LEG_M = 0.85  # thigh + shin of an adult, used to guess the unit

_AXIS_LETTERS = ("x", "y", "z")


def _bucket(n: int, minimum: int = 1024) -> int:
    """Next power of two >= n (at least `minimum`): padded sizes keep jit compilations few."""
    return max(minimum, 1 << max(0, int(n - 1).bit_length()))


def _padded_call(fn, x: np.ndarray, fill: np.ndarray) -> np.ndarray:
    """Apply a jitted per-row function to rows (N, k) padded to a bucket size; float64 out."""
    n = x.shape[0]
    padded = np.broadcast_to(fill, (_bucket(n),) + x.shape[1:]).copy()
    padded[:n] = x
    out = fn(jnp.asarray(padded, jnp.float32))
    return np.asarray(out, np.float64)[:n]


@partial(jax.jit, static_argnames=("order",))
def _euler_to_quat(angles: jax.Array, order: str) -> jax.Array:
    return rot.euler_to_quat(angles, order)


_quat_to_matrix = jax.jit(rot.quat_to_matrix)
_slerp = jax.jit(rot.slerp)


# --------------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class BvhJoint:
    """One node of the hierarchy; End Sites are nodes with no channels and end_site=True."""

    name: str
    parent: int
    offset: np.ndarray
    channels: tuple[str, ...] = ()
    channel_start: int = 0
    end_site: bool = False

    @property
    def rotation_order(self) -> str:
        """Rotation axes in channel order, e.g. 'zxy' ('' without rotation channels)."""
        return "".join(c[0].lower() for c in self.channels if c.lower().endswith("rotation"))

    @property
    def position_axes(self) -> str:
        return "".join(c[0].lower() for c in self.channels if c.lower().endswith("position"))


@dataclasses.dataclass
class Bvh:
    """A parsed BVH file: joints in file order (parents first) and the motion (F, channels)."""

    joints: list[BvhJoint]
    motion: np.ndarray
    frame_time: float
    source: str = "<string>"
    comments: tuple[str, ...] = ()

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def parents(self) -> list[int]:
        return [j.parent for j in self.joints]

    @property
    def offsets(self) -> np.ndarray:
        return np.stack([j.offset for j in self.joints])

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def fps(self) -> float:
        """Frame rate, snapped to the nearest integer when the frame time is a rounded 1/n."""
        raw = 1.0 / self.frame_time
        near = round(raw)
        return float(near) if near > 0 and abs(raw - near) < 0.01 else raw

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise DataError(f"{self.source}: no joint named {name!r}") from None


_CHANNEL_RE = re.compile(r"^[xyz](position|rotation)$", re.IGNORECASE)


class _Tokens:
    """Whitespace tokens of the HIERARCHY block with line numbers for error messages."""

    def __init__(self, text: str, source: str):
        self.source = source
        self.items: list[tuple[str, int]] = []
        for lineno, line in enumerate(text.splitlines(), 1):
            for tok in line.split():
                self.items.append((tok, lineno))
        self.pos = 0

    def peek(self) -> str | None:
        return self.items[self.pos][0] if self.pos < len(self.items) else None

    def line(self) -> int:
        if not self.items:
            return 0
        return self.items[min(self.pos, len(self.items) - 1)][1]

    def next(self, what: str) -> str:
        if self.pos >= len(self.items):
            raise DataError(f"{self.source}: unexpected end of file, expected {what}")
        tok = self.items[self.pos][0]
        self.pos += 1
        return tok

    def expect(self, word: str) -> None:
        line = self.line()
        tok = self.next(repr(word))
        if tok.upper() != word.upper():
            raise DataError(f"{self.source}, line {line}: expected {word!r}, found {tok!r}")

    def number(self, what: str) -> float:
        line = self.line()
        tok = self.next(what)
        try:
            return float(tok)
        except ValueError:
            raise DataError(
                f"{self.source}, line {line}: expected a number for {what}, found {tok!r}"
            ) from None


def _parse_node(tokens: _Tokens, name: str, parent: int, joints: list[BvhJoint], start: int) -> int:
    """Parse '{ OFFSET ... CHANNELS ... children }' of a joint; returns the next channel index."""
    tokens.expect("{")
    tokens.expect("OFFSET")
    offset = np.array([tokens.number(f"OFFSET of {name}") for _ in range(3)], np.float64)
    channels: tuple[str, ...] = ()
    if (tokens.peek() or "").upper() == "CHANNELS":
        tokens.next("CHANNELS")
        line = tokens.line()
        count = tokens.number(f"channel count of {name}")
        if count != int(count) or count < 0:
            raise DataError(
                f"{tokens.source}, line {line}: bad channel count {count} for joint {name!r}"
            )
        channels = tuple(tokens.next(f"channel of {name}") for _ in range(int(count)))
        for c in channels:
            if not _CHANNEL_RE.match(c):
                raise DataError(
                    f"{tokens.source}, line {line}: joint {name!r} has unknown channel {c!r} "
                    "(expected X/Y/Z position or rotation)"
                )
        rot_axes = [c[0].lower() for c in channels if c.lower().endswith("rotation")]
        pos_axes = [c[0].lower() for c in channels if c.lower().endswith("position")]
        if len(set(rot_axes)) != len(rot_axes) or len(set(pos_axes)) != len(pos_axes):
            raise DataError(
                f"{tokens.source}, line {line}: joint {name!r} repeats a channel: {channels}"
            )
    index = len(joints)
    joints.append(BvhJoint(name, parent, offset, channels, start))
    start += len(channels)
    while True:
        line = tokens.line()
        tok = tokens.next(f"'}}' closing joint {name!r}")
        upper = tok.upper()
        if tok == "}":
            return start
        if upper == "JOINT":
            child = tokens.next("joint name")
            start = _parse_node(tokens, child, index, joints, start)
        elif upper == "END":
            tokens.expect("Site")
            tokens.expect("{")
            tokens.expect("OFFSET")
            end_offset = np.array(
                [tokens.number(f"End Site OFFSET of {name}") for _ in range(3)], np.float64
            )
            tokens.expect("}")
            joints.append(BvhJoint(f"{name}_End", index, end_offset, (), start, end_site=True))
        else:
            raise DataError(
                f"{tokens.source}, line {line}: unexpected {tok!r} inside joint {name!r}"
            )


def parse_bvh(text: str, source: str = "<string>") -> Bvh:
    """Parse BVH text; raises DataError naming `source` and the line at fault."""
    match = re.search(r"^\s*MOTION\s*$", text, re.MULTILINE)
    if match is None:
        raise DataError(f"{source}: no MOTION section (is this a BVH file?)")
    head, body = text[: match.start()], text[match.end() :]
    comments = tuple(ln.strip() for ln in head.splitlines() if ln.strip().startswith(("#", "//")))
    head = "\n".join("" if ln.strip().startswith(("#", "//")) else ln for ln in head.splitlines())
    tokens = _Tokens(head, source)
    tokens.expect("HIERARCHY")
    tokens.expect("ROOT")
    joints: list[BvhJoint] = []
    num_channels = _parse_node(tokens, tokens.next("root name"), -1, joints, 0)
    if tokens.peek() is not None:
        extra = tokens.peek()
        hint = " (several ROOTs are not supported)" if extra.upper() == "ROOT" else ""
        raise DataError(
            f"{source}, line {tokens.line()}: unexpected {extra!r} after the hierarchy{hint}"
        )
    if len(set(j.name for j in joints)) != len(joints):
        dup = sorted({j.name for j in joints if [k.name for k in joints].count(j.name) > 1})
        raise DataError(f"{source}: duplicate joint names {dup}")
    frames_m = re.search(r"Frames\s*:\s*(\d+)", body)
    time_m = re.search(r"Frame\s+Time\s*:\s*([-+0-9.eE]+)", body)
    if frames_m is None or time_m is None:
        raise DataError(f"{source}: MOTION section lacks 'Frames:' or 'Frame Time:'")
    num_frames = int(frames_m.group(1))
    frame_time = float(time_m.group(1))
    if not frame_time > 0:
        raise DataError(f"{source}: Frame Time must be positive, got {frame_time}")
    values_text = body[time_m.end() :]
    try:
        values = np.array(values_text.split(), dtype=np.float64)
    except ValueError as exc:
        raise DataError(f"{source}: non-numeric value in the MOTION data ({exc})") from None
    expected = num_frames * num_channels
    if values.size != expected:
        whole = values.size // num_channels if num_channels else 0
        raise DataError(
            f"{source}: header declares {num_frames} frames x {num_channels} channels = {expected} values, "
            f"the file has {values.size} ({whole} whole frames); the file is truncated or malformed"
        )
    if num_frames < 1:
        raise DataError(f"{source}: no frames")
    motion = values.reshape(num_frames, num_channels)
    if not np.isfinite(motion).all():
        raise DataError(f"{source}: non-finite values in the MOTION data")
    return Bvh(joints, motion, frame_time, source, comments)


def read_bvh(path: str | Path) -> Bvh:
    """Read and parse a BVH file."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise DataError(f"{path}: unreadable ({exc})") from exc
    return parse_bvh(text, str(path))


# --------------------------------------------------------------------------------------------
# Channels, resampling, forward kinematics
# --------------------------------------------------------------------------------------------


def local_rotations(bvh: Bvh) -> np.ndarray:
    """(F, J, 4) local quaternions (w, x, y, z) from the rotation channels (identity where none).

    Joints sharing a rotation order are converted in one `rotations.euler_to_quat` call; missing
    axes (joints with fewer than three rotation channels) get angle 0, appended after the listed
    ones, which leaves the product of the listed rotations unchanged.
    """
    num_frames, num_joints = bvh.num_frames, len(bvh.joints)
    quats = np.zeros((num_frames, num_joints, 4), np.float64)
    quats[..., 0] = 1.0
    by_order: dict[str, list[tuple[int, list[int]]]] = {}
    for j, joint in enumerate(bvh.joints):
        order = joint.rotation_order
        if not order:
            continue
        cols = [
            joint.channel_start + i
            for i, c in enumerate(joint.channels)
            if c.lower().endswith("rotation")
        ]
        full = order + "".join(a for a in _AXIS_LETTERS if a not in order)
        by_order.setdefault(full, []).append((j, cols + [-1] * (3 - len(cols))))
    for order, items in by_order.items():
        idx = np.array([cols for _, cols in items])  # (n, 3), -1 = missing axis
        angles = np.where(idx >= 0, bvh.motion[:, np.maximum(idx, 0)], 0.0)  # (F, n, 3)
        flat = np.deg2rad(angles).reshape(-1, 3)
        q = _padded_call(lambda a: _euler_to_quat(a, order), flat, np.zeros(3))
        quats[:, [j for j, _ in items]] = q.reshape(angles.shape[:2] + (4,))
    return quats


def local_translations(bvh: Bvh, positions: str = "replace") -> np.ndarray:
    """(F, J, 3) local translations: OFFSETs, with position channels replacing (or added to) them."""
    if positions not in ("replace", "add"):
        raise ValueError(f"positions must be 'replace' or 'add', got {positions!r}")
    trans = np.broadcast_to(bvh.offsets, (bvh.num_frames, len(bvh.joints), 3)).copy()
    for j, joint in enumerate(bvh.joints):
        for i, c in enumerate(joint.channels):
            if c.lower().endswith("position"):
                axis = _AXIS_LETTERS.index(c[0].lower())
                value = bvh.motion[:, joint.channel_start + i]
                trans[:, j, axis] = value if positions == "replace" else trans[:, j, axis] + value
    return trans


def resample_times(num_frames: int, src_fps: float, dst_fps: float) -> np.ndarray:
    """Source-frame coordinates (fractional) of the output frames k / dst_fps within the clip."""
    duration = (num_frames - 1) / src_fps
    count = int(math.floor(duration * dst_fps + 1e-6)) + 1
    return np.arange(count) * (src_fps / dst_fps)


def resample(quats: np.ndarray, trans: np.ndarray, src_fps: float, dst_fps: float = TARGET_FPS):
    """Resample local rotations by SLERP and translations linearly to `dst_fps`.

    quats (F, J, 4), trans (F, J, 3) -> (T, J, 4), (T, J, 3). When the ratio is an integer this
    picks every n-th frame exactly (the HumanML3D stride).
    """
    num_frames = quats.shape[0]
    pos = resample_times(num_frames, src_fps, dst_fps)
    lo = np.clip(np.floor(pos + 1e-9).astype(int), 0, num_frames - 1)
    hi = np.minimum(lo + 1, num_frames - 1)
    frac = np.clip(pos - lo, 0.0, 1.0)
    frac = np.where(frac < 1e-9, 0.0, frac)
    if not frac.any():
        return quats[lo], trans[lo]
    num_joints = quats.shape[1]
    t = np.broadcast_to(frac[:, None, None], (len(pos), num_joints, 1))
    rows = np.concatenate([quats[lo], quats[hi], t], axis=-1).reshape(-1, 9)
    ident = np.array([1.0, 0, 0, 0, 1.0, 0, 0, 0, 0])
    q = _padded_call(lambda r: _slerp(r[:, 0:4], r[:, 4:8], r[:, 8]), rows, ident).reshape(
        quats[lo].shape
    )
    q = np.where(frac[:, None, None] == 0.0, quats[lo], q)
    tr = trans[lo] + frac[:, None, None] * (trans[hi] - trans[lo])
    return q, tr


def forward_kinematics(bvh: Bvh, quats: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """World positions (T, J, 3) of every node (End Sites included), in file units.

    position_j = position_parent + R_parent (translation_j), R_j = R_parent * local_j.
    """
    flat = quats.reshape(-1, 4)
    mats = _padded_call(_quat_to_matrix, flat, np.array([1.0, 0, 0, 0])).reshape(
        quats.shape[:-1] + (3, 3)
    )
    glob = np.empty_like(mats)
    pos = np.empty(trans.shape, np.float64)
    for j, joint in enumerate(bvh.joints):
        p = joint.parent
        if p < 0:
            glob[:, j] = mats[:, j]
            pos[:, j] = trans[:, j]
        else:
            glob[:, j] = glob[:, p] @ mats[:, j]
            pos[:, j] = pos[:, p] + np.einsum("tij,tj->ti", glob[:, p], trans[:, j])
    return pos


def rest_positions(bvh: Bvh) -> np.ndarray:
    """(J, 3) positions of the hierarchy with zero rotations and the OFFSETs as translations."""
    pos = np.zeros((len(bvh.joints), 3))
    for j, joint in enumerate(bvh.joints):
        pos[j] = joint.offset + (pos[joint.parent] if joint.parent >= 0 else 0.0)
    return pos


def bvh_positions(bvh: Bvh, fps: float | None = None, positions: str = "replace") -> np.ndarray:
    """Joint positions (T, J, 3) in file units, resampled to `fps` (None keeps the file's rate)."""
    quats, trans = local_rotations(bvh), local_translations(bvh, positions)
    if fps is not None:
        quats, trans = resample(quats, trans, bvh.fps, fps)
    return forward_kinematics(bvh, quats, trans)


def position_mode(bvh: Bvh) -> tuple[str, list[str]]:
    """Guess how position channels relate to OFFSETs: 'replace' or 'add', with notes.

    Joints whose OFFSET is zero do not care. For the others, channel values that hover around
    the OFFSET mean 'replace' (absolute local position); values near zero mean 'add' (a delta).
    """
    trans = local_translations(bvh, "replace")
    votes, notes = [], []
    for j, joint in enumerate(bvh.joints):
        if not joint.position_axes:
            continue
        axes = [_AXIS_LETTERS.index(a) for a in joint.position_axes]
        off = joint.offset[axes]
        if np.linalg.norm(off) < 1e-9:
            continue
        mean = trans[:, j, axes].mean(axis=0)
        mode = "add" if np.linalg.norm(mean) < np.linalg.norm(mean - off) else "replace"
        votes.append(mode)
        notes.append(
            f"{joint.name}: position channels {'added to' if mode == 'add' else 'replace'} its OFFSET "
            f"{np.round(joint.offset, 3).tolist()} (guessed from their mean)"
        )
    mode = "add" if votes and votes.count("add") > votes.count("replace") else "replace"
    return mode, notes


# --------------------------------------------------------------------------------------------
# Joint mapping to the 22 HumanML3D joints
# --------------------------------------------------------------------------------------------

LIMB_JOINTS = tuple(
    f"{side}_{part}"
    for part in ("hip", "knee", "ankle", "foot", "shoulder", "elbow", "wrist")
    for side in ("left", "right")
)

# Built-in maps: target joint -> source joint name, or ("between", A, B, t): A + t (B - A).
BUILTIN_MAPS: dict[str, dict[str, object]] = {
    # CMU BVH conversion (e.g. the 131_* files): zero-length LHipJoint/lowerback/lowerneck/Collar.
    "cmu": {
        "pelvis": "Hips",
        "left_hip": "LeftHip",
        "right_hip": "RightHip",
        "left_knee": "LeftKnee",
        "right_knee": "RightKnee",
        "left_ankle": "LeftAnkle",
        "right_ankle": "RightAnkle",
        "left_foot": "LeftToe",
        "right_foot": "RightToe",
        "spine1": "Chest",
        "spine2": ("between", "Chest", "Chest2", 0.65),
        "spine3": "Chest2",
        "neck": "Neck",
        "head": "Head",
        "left_collar": ("between", "Chest2", "LeftShoulder", 0.5),
        "right_collar": ("between", "Chest2", "RightShoulder", 0.5),
        "left_shoulder": "LeftShoulder",
        "right_shoulder": "RightShoulder",
        "left_elbow": "LeftElbow",
        "right_elbow": "RightElbow",
        "left_wrist": "LeftWrist",
        "right_wrist": "RightWrist",
    },
    # The MotionBuilder-friendly CMU BVH naming (e.g. 01_01.bvh): Spine/Spine1, Neck/Neck1.
    "cmu_mb": {
        "pelvis": "Hips",
        "left_hip": "LeftUpLeg",
        "right_hip": "RightUpLeg",
        "left_knee": "LeftLeg",
        "right_knee": "RightLeg",
        "left_ankle": "LeftFoot",
        "right_ankle": "RightFoot",
        "left_foot": "LeftToeBase",
        "right_foot": "RightToeBase",
        "spine1": "Spine",
        "spine2": ("between", "Spine", "Spine1", 0.65),
        "spine3": "Spine1",
        "neck": "Neck1",
        "head": "Head",
        "left_collar": ("between", "Spine1", "LeftArm", 0.5),
        "right_collar": ("between", "Spine1", "RightArm", 0.5),
        "left_shoulder": "LeftArm",
        "right_shoulder": "RightArm",
        "left_elbow": "LeftForeArm",
        "right_elbow": "RightForeArm",
        "left_wrist": "LeftHand",
        "right_wrist": "RightHand",
    },
    # iClone / Character Creator (CC_Base_*): twist, share, finger and face bones are ignored.
    "iclone": {
        "pelvis": "CC_Base_Pelvis",
        "left_hip": "CC_Base_L_Thigh",
        "right_hip": "CC_Base_R_Thigh",
        "left_knee": "CC_Base_L_Calf",
        "right_knee": "CC_Base_R_Calf",
        "left_ankle": "CC_Base_L_Foot",
        "right_ankle": "CC_Base_R_Foot",
        "left_foot": "CC_Base_L_ToeBase",
        "right_foot": "CC_Base_R_ToeBase",
        "spine1": "CC_Base_Spine01",
        "spine2": ("between", "CC_Base_Spine01", "CC_Base_Spine02", 0.65),
        "spine3": "CC_Base_Spine02",
        "neck": "CC_Base_NeckTwist01",
        "head": "CC_Base_Head",
        "left_collar": "CC_Base_L_Clavicle",
        "right_collar": "CC_Base_R_Clavicle",
        "left_shoulder": "CC_Base_L_Upperarm",
        "right_shoulder": "CC_Base_R_Upperarm",
        "left_elbow": "CC_Base_L_Forearm",
        "right_elbow": "CC_Base_R_Forearm",
        "left_wrist": "CC_Base_L_Hand",
        "right_wrist": "CC_Base_R_Hand",
    },
    # What `export_bvh` writes: the HumanML3D joint names themselves.
    "humanml3d": {name: name for name in topo.JOINT_NAMES},
}


@dataclasses.dataclass(frozen=True)
class JointSource:
    """Where a target joint comes from: a weighted sum of source joint positions (weights sum to 1)."""

    terms: tuple[tuple[int, float], ...]
    how: str  # "map", "builtin:<name>", "heuristic", "structure", "placed"

    @staticmethod
    def single(j: int, how: str) -> "JointSource":
        return JointSource(((j, 1.0),), how)

    @staticmethod
    def mix(a: "JointSource", b: "JointSource", t: float, how: str = "placed") -> "JointSource":
        """(1 - t) a + t b."""
        w: dict[int, float] = {}
        for src, scale in ((a, 1.0 - t), (b, t)):
            for j, v in src.terms:
                w[j] = w.get(j, 0.0) + scale * v
        return JointSource(tuple((j, v) for j, v in w.items() if abs(v) > 1e-12), how)

    @property
    def joint(self) -> int:
        """The source joint with the largest weight (the joint itself when not placed)."""
        return max(self.terms, key=lambda jv: jv[1])[0]

    @property
    def placed(self) -> bool:
        return len(self.terms) > 1

    def apply(self, positions: np.ndarray) -> np.ndarray:
        out = 0.0
        for j, w in self.terms:
            out = out + w * positions[..., j, :]
        return out

    def describe(self, names: Sequence[str]) -> str:
        if len(self.terms) == 1:
            return names[self.terms[0][0]]
        if len(self.terms) == 2:
            (a, wa), (b, wb) = self.terms
            return f"{wb:.2f} of the way {names[a]} -> {names[b]}"
        return " + ".join(f"{w:.2f} {names[j]}" for j, w in self.terms)


@dataclasses.dataclass(frozen=True)
class JointMapping:
    """The 22 target joints' sources in a BVH hierarchy."""

    sources: tuple[JointSource, ...]
    skeleton: str
    names: tuple[str, ...]
    notes: tuple[str, ...] = ()

    def apply(self, positions: np.ndarray) -> np.ndarray:
        """(..., J_source, 3) -> (..., 22, 3)."""
        return np.stack([s.apply(positions) for s in self.sources], axis=-2)

    def report(self) -> dict[str, dict[str, object]]:
        """{target joint: {"source": description, "how": how, "placed": bool}} in HumanML3D order."""
        return {
            target: {"source": src.describe(self.names), "how": src.how, "placed": src.placed}
            for target, src in zip(topo.JOINT_NAMES, self.sources)
        }


_CAMEL = re.compile(r"[A-Z]+(?=[A-Z][a-z])|[A-Z]?[a-z]+|[A-Z]+|\d+")
# Name tokens that say nothing about the body part (rig prefixes), and tokens of bones that are
# never one of the 22 joints (twist/helper bones, fingers, toes, face, props).
_PREFIX_TOKENS = frozenset("cc base bip bip01 mixamorig def org mch rig jnt bone b j sk rl".split())
_EXCLUDE = frozenset(
    """twist share roll nub end dummy ik pole helper adjust correct breast rib thumb index middle
    mid ring pinky finger fingers bigtoe pinkytoe ringtoe midtoe indextoe eye jaw tongue teeth
    facial upperjaw hair prop weapon tail""".split()
)
_LIMB_KEYWORDS = {
    "hip": ("upleg", "upperleg", "thigh", "hip", "femur"),
    "knee": ("leg", "lowerleg", "knee", "calf", "shin", "loleg", "tibia"),
    "ankle": ("foot", "ankle"),
    "foot": ("toebase", "toe", "toes", "ball", "toe0"),
    "collar": ("collar", "clavicle", "shoulder"),
    "shoulder": ("upperarm", "arm", "shldr", "uparm", "humerus", "shoulder"),
    "elbow": ("forearm", "lowerarm", "elbow", "loarm", "radius"),
    "wrist": ("hand", "wrist"),
}


def _name_tokens(name: str) -> list[str]:
    name = name.split(":")[-1]
    tokens = []
    for part in re.split(r"[^A-Za-z0-9]+", name):
        tokens += [t.lower() for t in _CAMEL.findall(part)]
    return tokens


def _classify(name: str) -> tuple[str | None, str, list[str]]:
    """(side 'left'/'right'/None, part string, tokens) of a joint name."""
    tokens = _name_tokens(name)
    side = None
    rest = []
    for tok in tokens:
        if tok in ("left", "l") and side is None:
            side = "left"
        elif tok in ("right", "r") and side is None:
            side = "right"
        elif tok not in _PREFIX_TOKENS:
            rest.append(tok)
    if side is None and rest:  # 'lefthand', 'rightfoot' style (one lower-case token)
        for prefix, s in (("left", "left"), ("right", "right")):
            if rest[0].startswith(prefix) and len(rest[0]) > len(prefix):
                side, rest[0] = s, rest[0][len(prefix) :]
    return side, "".join(t for t in rest if not t.isdigit()), tokens


class _Tree:
    """Ancestry helpers over a BVH hierarchy."""

    def __init__(self, bvh: Bvh):
        self.bvh = bvh
        self.parents = bvh.parents
        self.rest = rest_positions(bvh)

    def ancestors(self, j: int) -> list[int]:
        out = []
        while j >= 0:
            out.append(j)
            j = self.parents[j]
        return out  # j, parent, ..., root

    def is_ancestor(self, a: int, b: int) -> bool:
        return a in self.ancestors(b)

    def lca(self, a: int, b: int) -> int:
        anc = set(self.ancestors(a))
        for j in self.ancestors(b):
            if j in anc:
                return j
        return 0

    def path(self, a: int, b: int) -> list[int]:
        """Nodes from a to b through their common ancestor, both ends included."""
        c = self.lca(a, b)
        up = self.ancestors(a)
        up = up[: up.index(c) + 1]
        down = self.ancestors(b)
        down = down[: down.index(c)]
        return up + down[::-1]

    def distinct(self, nodes: Sequence[int], eps: float) -> list[int]:
        """Drop nodes at the same rest position as the previous kept one."""
        out: list[int] = []
        for n in nodes:
            if not out or np.linalg.norm(self.rest[n] - self.rest[out[-1]]) > eps:
                out.append(n)
        return out


def _limb_candidates(bvh: Bvh) -> dict[tuple[str, str], list[tuple[int, int]]]:
    """{(side, part): [(priority, joint index), ...]} from joint names."""
    found: dict[tuple[str, str], list[tuple[int, int]]] = {}
    for j, joint in enumerate(bvh.joints):
        if joint.end_site:
            continue
        side, part, tokens = _classify(joint.name)
        if (
            side is None
            or any(t in _EXCLUDE for t in tokens)
            or any(x in part for x in ("twist", "share"))
        ):
            continue
        for target, keywords in _LIMB_KEYWORDS.items():
            if part in keywords:
                found.setdefault((side, target), []).append((keywords.index(part), j))
    return found


def _pick(cands: list[tuple[int, int]], tree: _Tree, exclude: set[int] = frozenset()) -> int | None:
    cands = [c for c in cands if c[1] not in exclude]
    if not cands:
        return None
    return min(cands, key=lambda c: (c[0], len(tree.ancestors(c[1]))))[1]


_ARM_PARTS = ("upperarm", "arm", "shldr", "uparm", "humerus")
_LIMB_CHAINS = (("hip", "knee", "ankle", "foot"), ("collar", "shoulder", "elbow", "wrist"))


def _heuristic_limbs(bvh: Bvh, tree: _Tree) -> dict[str, int]:
    """Limb and collar joints found by name, checked against the hierarchy.

    'Shoulder' is ambiguous: with a Collar/Clavicle joint it is the upper arm (CMU), with an
    Arm/UpperArm joint it is the collar (MotionBuilder/Mixamo naming).
    """
    cands = _limb_candidates(bvh)
    out: dict[str, int] = {}
    for side in ("left", "right"):
        get = lambda part: cands.get((side, part), [])  # noqa: E731
        part_of = lambda c: _classify(bvh.names[c[1]])[1]  # noqa: E731
        collars = [c for c in get("collar") if part_of(c) in ("collar", "clavicle")]
        arms = [c for c in get("shoulder") if part_of(c) in _ARM_PARTS]
        shoulders = [c for c in get("shoulder") if part_of(c) == "shoulder"]
        if collars:
            collar, shoulder = _pick(collars, tree), _pick(arms or shoulders, tree)
        elif arms:
            collar, shoulder = _pick(shoulders, tree), _pick(arms, tree)
        else:
            collar, shoulder = None, _pick(shoulders, tree)
        picks = {
            part: _pick(get(part), tree)
            for part in ("hip", "knee", "ankle", "foot", "elbow", "wrist")
        }
        picks.update(collar=collar, shoulder=shoulder)
        if picks["foot"] is None and picks["ankle"] is not None:
            ends = [
                j for j, jt in enumerate(bvh.joints) if jt.end_site and jt.parent == picks["ankle"]
            ]
            picks["foot"] = ends[0] if ends else None
        for part, j in picks.items():
            if j is not None:
                out[f"{side}_{part}"] = j
    return out


def _check_chains(bvh: Bvh, tree: _Tree, chosen: dict[str, JointSource]) -> None:
    """Each limb joint must lie below the previous one of its chain in the source hierarchy."""
    for side in ("left", "right"):
        for chain in _LIMB_CHAINS:
            names = [
                f"{side}_{p}"
                for p in chain
                if f"{side}_{p}" in chosen and not chosen[f"{side}_{p}"].placed
            ]
            for upper, lower in zip(names, names[1:]):
                a, b = chosen[upper].joint, chosen[lower].joint
                if not tree.is_ancestor(a, b):
                    raise DataError(
                        f"{bvh.source}: {lower} -> {bvh.names[b]} is not below {upper} -> {bvh.names[a]} "
                        "in the hierarchy; give a joint map (--map MAP.json)"
                    )


def _parse_entry(entry: object, bvh: Bvh, target: str, where: str, how: str) -> JointSource:
    if isinstance(entry, str):
        if entry not in bvh.names:
            raise DataError(
                f"{where}: {target} maps to {entry!r}, which is not a joint of {bvh.source}"
            )
        return JointSource.single(bvh.names.index(entry), how)
    if isinstance(entry, Mapping):
        between = entry.get("between")
        if not isinstance(between, (list, tuple)) or len(between) != 2:
            raise DataError(f"{where}: {target}: 'between' needs two joint names, got {between!r}")
        entry = ("between", between[0], between[1], entry.get("t", 0.5))
    if isinstance(entry, (list, tuple)) and len(entry) == 4 and entry[0] == "between":
        _, a, b, t = entry
        try:
            t = float(t)
        except (TypeError, ValueError):
            raise DataError(f"{where}: {target}: 't' must be a number, got {t!r}") from None
        return JointSource.mix(
            _parse_entry(a, bvh, target, where, how),
            _parse_entry(b, bvh, target, where, how),
            t,
            how,
        )
    raise DataError(
        f'{where}: {target}: expected a joint name or {{"between": [A, B], "t": x}}, got {entry!r}'
    )


def load_joint_map(path: str | Path) -> dict[str, object]:
    """Read a JSON joint map {target joint: source name | {"between": [A, B], "t": x}}."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: joint map file not found")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected a JSON object {{target joint: source joint}}")
    return {k: v for k, v in data.items() if not k.startswith("_")}


def _builtin_names(mapping: Mapping[str, object]) -> set[str]:
    needed: set[str] = set()
    for entry in mapping.values():
        needed |= {entry} if isinstance(entry, str) else set(entry[1:3])
    return needed


def detect_skeleton(bvh: Bvh) -> str | None:
    """The built-in map whose joint names all exist in the file, or None."""
    names = set(bvh.names)
    for family, mapping in BUILTIN_MAPS.items():
        if _builtin_names(mapping) <= names:
            return family
    return None


def resolve_mapping(
    bvh: Bvh, joint_map: Mapping[str, object] | str | Path | None = None, skeleton: str = "auto"
) -> JointMapping:
    """Pick a source for each of the 22 target joints.

    Order: the user's `joint_map` (JSON path or dict; may be partial), else a built-in map when
    every name it needs exists (`skeleton` = 'auto' or a BUILTIN_MAPS key; 'heuristic' skips
    them), then names and the hierarchy for whatever is left. Spine, neck and collar joints the
    source lacks (or has at the same place as their parent) are placed along the source chain;
    a limb joint that cannot be found raises DataError naming it.
    """
    where = bvh.source
    if isinstance(joint_map, (str, Path)):
        where = str(joint_map)
        joint_map = load_joint_map(joint_map)
    tree = _Tree(bvh)
    eps = 1e-4 * max(float(np.ptp(tree.rest, axis=0).max()), 1e-9)
    chosen: dict[str, JointSource] = {}
    notes: list[str] = []
    family = "heuristic"
    if joint_map:
        unknown = sorted(set(joint_map) - set(topo.JOINT_NAMES))
        if unknown:
            raise DataError(
                f"{where}: unknown target joints {unknown}; valid names: {', '.join(topo.JOINT_NAMES)}"
            )
        for target, entry in joint_map.items():
            chosen[target] = _parse_entry(entry, bvh, target, where, "map")
        family = "map"
    elif skeleton != "heuristic":
        builtin = detect_skeleton(bvh) if skeleton == "auto" else skeleton
        if builtin is not None:
            if builtin not in BUILTIN_MAPS:
                raise DataError(
                    f"unknown skeleton {builtin!r}; built-in maps: {', '.join(BUILTIN_MAPS)}"
                )
            for target, entry in BUILTIN_MAPS[builtin].items():
                chosen[target] = _parse_entry(
                    entry, bvh, target, f"built-in map {builtin!r}", f"builtin:{builtin}"
                )
            family = builtin
    _fill_heuristic(bvh, tree, chosen, notes, eps)
    _check_chains(bvh, tree, chosen)
    _check_bones(bvh, tree, chosen, eps)
    for target in topo.JOINT_NAMES:
        if chosen[target].placed:
            notes.append(
                f"{target} placed {chosen[target].describe(bvh.names)} (no matching source joint)"
            )
    sources = tuple(chosen[name] for name in topo.JOINT_NAMES)
    return JointMapping(sources, family, tuple(bvh.names), tuple(notes))


def _fill_heuristic(
    bvh: Bvh, tree: _Tree, chosen: dict[str, JointSource], notes: list[str], eps: float
) -> None:
    """Fill targets missing from `chosen` by names, structure and placement along chains."""
    limbs = _heuristic_limbs(bvh, tree)
    for target in LIMB_JOINTS:
        if target in chosen:
            continue
        if target not in limbs:
            raise DataError(
                f"{bvh.source}: cannot find the source joint for {target!r} (limb joints must exist); "
                "give a joint map (--map MAP.json) naming it"
            )
        chosen[target] = JointSource.single(limbs[target], "heuristic")
    if "pelvis" not in chosen:
        chosen["pelvis"] = JointSource.single(
            tree.lca(chosen["left_hip"].joint, chosen["right_hip"].joint), "structure"
        )
    for side in ("left", "right"):
        key = f"{side}_collar"
        if key not in chosen and key in limbs:
            chosen[key] = JointSource.single(limbs[key], "heuristic")
    if "spine3" not in chosen:
        arm_l = chosen.get("left_collar", chosen["left_shoulder"]).joint
        arm_r = chosen.get("right_collar", chosen["right_shoulder"]).joint
        chosen["spine3"] = JointSource.single(tree.lca(arm_l, arm_r), "structure")
    _fill_spine(bvh, tree, chosen, eps)
    _fill_neck_head(bvh, tree, chosen, eps)
    spine3_rest = chosen["spine3"].apply(tree.rest)
    for side in ("left", "right"):
        key = f"{side}_collar"
        src = chosen.get(key)
        if src is not None and np.linalg.norm(src.apply(tree.rest) - spine3_rest) > eps:
            continue
        if src is not None:
            notes.append(f"{key}: {src.describe(bvh.names)} sits on spine3; placed instead")
        chosen[key] = JointSource.mix(chosen["spine3"], chosen[f"{side}_shoulder"], 0.5)


def _fill_spine(bvh: Bvh, tree: _Tree, chosen: dict[str, JointSource], eps: float) -> None:
    """spine1/spine2 from the source joints strictly between pelvis and spine3.

    With at least as many such joints as are needed, the ones whose positions along the chain
    (as length fractions) best match the target skeleton's are taken, in order; with fewer,
    the missing joints are placed on the chain at the target's length fractions.
    """
    need = [n for n in ("spine1", "spine2") if n not in chosen]
    if not need:
        return
    pelvis, top = chosen["pelvis"].joint, chosen["spine3"].joint
    nodes = tree.distinct(tree.path(pelvis, top), eps)
    if len(nodes) < 2:
        raise DataError(
            f"{bvh.source}: the spine chain {bvh.names[pelvis]} -> {bvh.names[top]} has no length"
        )
    seg = np.linalg.norm(np.diff(tree.rest[nodes], axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum()
    lengths = topo.TARGET_BONE_LENGTHS
    total = lengths[3] + lengths[6] + lengths[9]
    fraction = {"spine1": lengths[3] / total, "spine2": (lengths[3] + lengths[6]) / total}
    inner = list(range(1, len(nodes) - 1))
    picks: dict[str, int] = {}
    if len(inner) >= len(need):
        best = None
        for combo in itertools.combinations(inner, len(need)):
            cost = sum(abs(cum[i] - fraction[name]) for i, name in zip(combo, need))
            best = (cost, combo) if best is None or cost < best[0] else best
        picks = dict(zip(need, best[1]))
    elif inner:  # one joint for two targets: it takes the nearer one
        name = min(need, key=lambda n: abs(cum[inner[0]] - fraction[n]))
        picks = {name: inner[0]}
    for name in need:
        if name in picks:
            chosen[name] = JointSource.single(nodes[picks[name]], "heuristic")
            continue
        f = fraction[name]
        k = int(np.clip(np.searchsorted(cum, f) - 1, 0, len(nodes) - 2))
        t = round(float((f - cum[k]) / (cum[k + 1] - cum[k])), 4)
        chosen[name] = JointSource.mix(
            JointSource.single(nodes[k], ""), JointSource.single(nodes[k + 1], ""), t
        )


def _fill_neck_head(bvh: Bvh, tree: _Tree, chosen: dict[str, JointSource], eps: float) -> None:
    """head by name above spine3 (else the neck chain's End Site); neck on the chain between."""
    anchor = chosen["spine3"].joint
    arm_roots = {
        chosen.get(f"{s}_collar", chosen[f"{s}_shoulder"]).joint for s in ("left", "right")
    }

    def above(j: int) -> bool:
        """Below spine3 in the hierarchy but not in an arm."""
        in_arm = any(tree.is_ancestor(r, j) for r in arm_roots if r != anchor)
        return tree.is_ancestor(anchor, j) and j != anchor and not in_arm

    if "head" not in chosen:
        heads = [
            j
            for j, jt in enumerate(bvh.joints)
            if not jt.end_site and _classify(jt.name)[1] == "head" and above(j)
        ]
        if not heads:
            necks = [
                j
                for j in range(len(bvh.joints))
                if "neck" in _name_tokens(bvh.names[j]) and above(j)
            ]
            heads = [
                j
                for j, jt in enumerate(bvh.joints)
                if jt.end_site and necks and tree.is_ancestor(necks[-1], j)
            ]
        if not heads:
            raise DataError(
                f"{bvh.source}: cannot find the source joint for 'head'; give a joint map naming it"
            )
        chosen["head"] = JointSource.single(
            min(heads, key=lambda j: len(tree.ancestors(j))), "heuristic"
        )
    if "neck" in chosen:
        return
    head = chosen["head"].joint
    chain = tree.distinct(tree.path(anchor, head), eps)[1:-1]
    named = [j for j in chain if "neck" in _name_tokens(bvh.names[j])]
    if named or chain:
        chosen["neck"] = JointSource.single((named or chain)[0], "heuristic")
        return
    lengths = topo.TARGET_BONE_LENGTHS
    t = round(float(lengths[12] / (lengths[12] + lengths[15])), 4)
    chosen["neck"] = JointSource.mix(chosen["spine3"], chosen["head"], t)


def _check_bones(bvh: Bvh, tree: _Tree, chosen: dict[str, JointSource], eps: float) -> None:
    """Every target bone must have a length in the rest pose."""
    rest = {name: chosen[name].apply(tree.rest) for name in topo.JOINT_NAMES}
    for parent, child in topo.BONES:
        pn, cn = topo.JOINT_NAMES[parent], topo.JOINT_NAMES[child]
        if np.linalg.norm(rest[cn] - rest[pn]) <= eps:
            raise DataError(
                f"{bvh.source}: {cn} ({chosen[cn].describe(bvh.names)}) is at the same place as its parent "
                f"{pn} ({chosen[pn].describe(bvh.names)}); map {cn} to another joint (--map MAP.json)"
            )


# --------------------------------------------------------------------------------------------
# Units, up axis, import
# --------------------------------------------------------------------------------------------


def _leg_length(mapping: JointMapping, positions: np.ndarray) -> float:
    """Mean thigh + shin length (file units) of the mapped joints at positions (J, 3)."""
    j = mapping.apply(positions)
    idx = topo.JOINT_INDEX
    out = []
    for side in ("left", "right"):
        hip, knee, ankle = (j[idx[f"{side}_{p}"]] for p in ("hip", "knee", "ankle"))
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
    """A unit named in a header comment such as '# units: cm' (non-standard but common), else None."""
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
    return ("+" if v[axis] >= 0 else "-") + _AXIS_LETTERS[axis]


def up_matrix(up: str) -> np.ndarray:
    """Proper rotation (3, 3) taking the given up axis onto +Y."""
    if up not in _UP_ROTATIONS:
        raise DataError(f"up axis must be auto or one of {', '.join(_UP_ROTATIONS)}, got {up!r}")
    axis, angle = _UP_ROTATIONS[up]
    q = rot.quat_about_axis(jnp.asarray(axis, jnp.float32), jnp.float32(angle))
    return np.round(np.asarray(rot.quat_to_matrix(q), np.float64), 6)


def _facing_check(joints: np.ndarray) -> str | None:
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


@dataclasses.dataclass
class BvhImport:
    """One imported clip.

    joints: (T, 22, 3) metres, Y up, at the output rate, as mapped (before HumanML3D processing);
    features: (T-1, 263) HumanML3D features; new_joints: (T-1, 22, 3) = decode(features), the
    HumanML3D convention for new_joints files; report: what was done, for report.json.
    """

    name: str
    joints: np.ndarray
    features: np.ndarray
    new_joints: np.ndarray
    report: dict


def _bucket_frames(n: int) -> int:
    """Padded clip length for the codec: a power of two, at least 256 frames (12.8 s).

    Compiling the codec takes seconds whatever the length, so few distinct shapes matter more
    than the little extra work on padding.
    """
    return _bucket(n, 256)


def humanml3d_features(
    joints: np.ndarray, mode: str = "reference"
) -> tuple[np.ndarray, np.ndarray]:
    """(T, 22, 3) metres -> (features (T-1, 263), new_joints = decode(features) (T-1, 22, 3)).

    The clip is padded (see `_bucket_frames`) with the codec's `length` argument so that
    clips of different lengths share compilations; results equal the unpadded codec.
    """
    n = joints.shape[0]
    if n < 2:
        raise DataError(f"a clip needs at least 2 frames at {TARGET_FPS:g} fps, got {n}")
    pad = _bucket_frames(n)
    padded = np.concatenate([joints, np.repeat(joints[-1:], pad - n, axis=0)]).astype(np.float32)
    feats = codec.encode(jnp.asarray(padded), mode=mode, length=n)
    new_joints = codec.decode(feats)
    return np.asarray(feats)[: n - 1], np.asarray(new_joints)[: n - 1]


def bvh_to_joints(
    bvh: Bvh,
    mapping: JointMapping,
    *,
    units: str | float = "auto",
    up: str = "auto",
    fps: float | None = TARGET_FPS,
    positions: str = "auto",
) -> tuple[np.ndarray, dict]:
    """(T, 22, 3) metres, Y up, at `fps` (None: the file's rate), and notes on what was done."""
    notes: list[str] = []
    mode = positions
    if positions == "auto":
        mode, pos_notes = position_mode(bvh)
        notes += pos_notes
    quats, trans = local_rotations(bvh), local_translations(bvh, mode)
    if fps is not None and abs(fps - bvh.fps) > 1e-6:
        quats, trans = resample(quats, trans, bvh.fps, fps)
    joints = mapping.apply(forward_kinematics(bvh, quats, trans))
    hint = header_units(bvh) if units == "auto" else None
    if hint is not None:
        notes.append(f"units {hint} taken from the file header")
    unit_name, scale, guessed = resolve_units(
        hint or units, _leg_length(mapping, rest_positions(bvh))
    )
    joints = joints * scale
    up_axis = detect_up(joints) if up == "auto" else up
    joints = joints @ up_matrix(up_axis).T
    leg = _leg_length(mapping, rest_positions(bvh)) * scale
    if not 0.5 < leg < 1.2:
        notes.append(f"leg length {leg:.3f} m after converting {unit_name}: check --units")
    facing = _facing_check(joints)
    if facing:
        notes.append(facing)
    if not np.isfinite(joints).all():
        raise DataError(f"{bvh.source}: forward kinematics produced non-finite positions")
    info = {
        "units": unit_name,
        "metres_per_unit": scale,
        "units_guessed": guessed,
        "leg_length_m": round(leg, 4),
        "up_axis": up_axis,
        "up_axis_guessed": up == "auto",
        "position_channels": mode,
        "warnings": notes,
    }
    return joints.astype(np.float32), info


def import_bvh(
    source: str | Path | Bvh,
    *,
    joint_map: Mapping[str, object] | str | Path | None = None,
    skeleton: str = "auto",
    units: str | float = "auto",
    up: str = "auto",
    fps: float = TARGET_FPS,
    positions: str = "auto",
    mode: str = "reference",
    name: str | None = None,
) -> BvhImport:
    """Read a BVH file (or a parsed `Bvh`) and process it into the HumanML3D representation.

    See the module docstring for the steps. `units`: 'auto' (guessed from the leg length),
    'm', 'cm', 'mm', 'inch', 'cmu' or metres per unit; `up`: 'auto' or '+y', '+z', ...;
    `positions`: how position channels combine with OFFSETs ('auto', 'replace', 'add');
    `mode`: the codec mode ('reference' reproduces the released HumanML3D data).
    """
    bvh = source if isinstance(source, Bvh) else read_bvh(source)
    name = name or (Path(bvh.source).stem if bvh.source != "<string>" else "clip")
    mapping = resolve_mapping(bvh, joint_map, skeleton)
    joints, info = bvh_to_joints(bvh, mapping, units=units, up=up, fps=fps, positions=positions)
    if joints.shape[0] < 2:
        raise DataError(
            f"{bvh.source}: {joints.shape[0]} frame(s) at {fps:g} fps; a clip needs at least 2"
        )
    features, new_joints = humanml3d_features(joints, mode)
    lengths = np.linalg.norm(
        new_joints - new_joints[:, list(max(p, 0) for p in topo.PARENTS)], axis=-1
    )[:, 1:]
    contact = features[:, codec.LAYOUT.foot_contact]
    report = {
        "file": bvh.source,
        "id": name,
        "skeleton": mapping.skeleton,
        "source_frames": bvh.num_frames,
        "source_fps": round(1.0 / bvh.frame_time, 4),
        "fps_used": bvh.fps,
        "duration_s": round((bvh.num_frames - 1) / bvh.fps, 4),
        "source_joints": sum(not j.end_site for j in bvh.joints),
        "fps": fps,
        "frames": int(joints.shape[0]),
        "feature_frames": int(features.shape[0]),
        **info,
        "mapping": mapping.report(),
        "warnings": list(mapping.notes) + info["warnings"],
        "bone_length_error_m": float(np.abs(lengths - topo.TARGET_BONE_LENGTHS[1:]).max()),
        "root_height_m": round(float(np.median(new_joints[:, 0, 1])), 4),
        "foot_contact_fraction": round(float(contact.mean()), 4),
        "mode": mode,
    }
    return BvhImport(name, joints, features, new_joints, report)


# --------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------

# BVH nodes of the exported skeleton: (name, parent name, HumanML3D joint or None for a
# zero-offset link, bone whose rotation the node carries). Links give each bone leaving a
# branching joint (pelvis, spine3) its own rotation, as the CMU files do with LHipJoint etc.
_LEAF_END = {
    "left_foot": 0.05,
    "right_foot": 0.05,
    "head": 0.10,
    "left_wrist": 0.08,
    "right_wrist": 0.08,
}


def _export_nodes() -> list[tuple[str, int, int | None, int]]:
    """[(name, parent node, joint index or None, rotation bone (-1 root frame))]."""
    children: dict[int, list[int]] = {}
    for j in range(1, topo.NUM_JOINTS):
        children.setdefault(topo.PARENTS[j], []).append(j)
    nodes: list[tuple[str, int, int | None, int]] = [("pelvis", -1, 0, -1)]

    def add(joint: int, parent_node: int) -> None:
        kids = children.get(joint, [])
        if len(kids) > 1:  # branching: the joint keeps its parent's rotation, links carry bones
            me = len(nodes)
            nodes.append((topo.JOINT_NAMES[joint], parent_node, joint, joint))
            for k in kids:
                link = len(nodes)
                nodes.append((f"{topo.JOINT_NAMES[joint]}_to_{topo.JOINT_NAMES[k]}", me, None, k))
                add(k, link)
            return
        me = len(nodes)
        nodes.append((topo.JOINT_NAMES[joint], parent_node, joint, kids[0] if kids else joint))
        for k in kids:
            add(k, me)

    for k in children[0]:
        link = len(nodes)
        nodes.append((f"pelvis_to_{topo.JOINT_NAMES[k]}", 0, None, k))
        add(k, link)
    return nodes


def _root_frame(joints: jax.Array) -> jax.Array:
    """(T, 4) body frame: x from right hip to left hip, y toward spine1, z = x cross y."""
    idx = topo.JOINT_INDEX
    x = rot.normalize(joints[:, idx["left_hip"]] - joints[:, idx["right_hip"]])
    up = joints[:, idx["spine1"]] - joints[:, idx["pelvis"]]
    z = rot.normalize(rot.cross(x, up))
    y = rot.cross(z, x)
    return rot.qfix(rot.matrix_to_quat(jnp.stack([x, y, z], axis=-1)), axis=0)


def continuous_euler(angles: np.ndarray) -> np.ndarray:
    """Make Tait-Bryan angles (T, ..., 3) radians continuous over time.

    Each frame takes whichever of the two equivalent triples (a, b, c) and (a+pi, pi-b, c+pi),
    shifted by whole turns, is nearest the previous frame (an "Euler filter").
    """
    out = np.array(angles, np.float64)
    two_pi = 2.0 * np.pi
    for t in range(1, out.shape[0]):
        prev = out[t - 1]
        a = out[t]
        alt = np.stack([a[..., 0] + np.pi, np.pi - a[..., 1], a[..., 2] + np.pi], axis=-1)
        best = None
        for cand in (a, alt):
            cand = cand + two_pi * np.round((prev - cand) / two_pi)
            dist = np.sum((cand - prev) ** 2, axis=-1, keepdims=True)
            best = (
                (cand, dist)
                if best is None
                else (np.where(dist < best[1], cand, best[0]), np.minimum(dist, best[1]))
            )
        out[t] = best[0]
    return out


def _as_joints(motion: np.ndarray, where: str) -> np.ndarray:
    motion = np.asarray(motion)
    if motion.ndim >= 1 and motion.shape[0] < 1:
        raise DataError(f"{where}: no frames")
    if motion.ndim == 2 and motion.shape[1] == codec.FEATURE_DIM:
        if not np.isfinite(motion).all():
            raise DataError(f"{where}: non-finite feature values")
        return np.asarray(codec.decode(jnp.asarray(motion, jnp.float32)), np.float64)
    if motion.ndim == 3 and motion.shape[1:] == (topo.NUM_JOINTS, 3):
        if not np.isfinite(motion).all():
            raise DataError(f"{where}: non-finite joint positions")
        return motion.astype(np.float64)
    raise DataError(
        f"{where}: shape {motion.shape}, expected joints (T, 22, 3) or features (T, {codec.FEATURE_DIM})"
    )


@partial(jax.jit, static_argnames=("order", "root_order"))
def _export_angles(joints: jax.Array, order: str, root_order: str) -> tuple[jax.Array, jax.Array]:
    """Joints (T, 22, 3) -> (joints on the target skeleton, Euler angles (T, nodes, 3) radians)."""
    j = kin.set_bone_lengths(joints, jnp.asarray(topo.TARGET_BONE_LENGTHS))
    acc = kin.accumulate_rotations(kin.swing_inverse_kinematics(j, _root_frame(j)))
    nodes = _export_nodes()
    glob = acc[:, np.array([max(bone, 0) for _, _, _, bone in nodes])]  # root: bone -1 -> acc[:, 0]
    parent_glob = glob[:, np.array([max(parent, 0) for _, parent, _, _ in nodes])]
    local = rot.qmul(rot.qinv(parent_glob[:, 1:]), glob[:, 1:])
    local = rot.qfix(jnp.concatenate([glob[:, :1], local], axis=1), axis=0)
    angles = jnp.concatenate(
        [
            rot.quat_to_euler(local[:, :1], root_order.lower()),
            rot.quat_to_euler(local[:, 1:], order.lower()),
        ],
        axis=1,
    )
    return j, angles


def export_bvh(
    motion: np.ndarray,
    *,
    fps: float = TARGET_FPS,
    units: str = "m",
    order: str = "ZYX",
    root_order: str = "YXZ",
    where: str = "motion",
) -> str:
    """Joints (T, 22, 3) metres or features (T, 263) -> BVH text on the HumanML3D target skeleton.

    Bone directions are kept and lengths set to the target's (kinematics.set_bone_lengths);
    rotations come from `kinematics.swing_inverse_kinematics` (sign-continuous through rotations.qfix) and are written as
    Euler angles made continuous by `continuous_euler`; `order`/`root_order` are the channel
    orders (the root's yaw comes first by default, so turning never nears gimbal lock).
    """
    joints = _as_joints(motion, where)
    if units not in UNITS:
        raise DataError(f"unknown units {units!r}; use one of {', '.join(UNITS)}")
    for o in (order, root_order):
        if sorted(o.lower()) != ["x", "y", "z"]:
            raise DataError(f"Euler order must be a permutation of XYZ, got {o!r}")
    n = joints.shape[0]
    pad = _bucket_frames(n)
    padded = np.concatenate([joints, np.repeat(joints[-1:], pad - n, axis=0)]).astype(np.float32)
    j, angles = _export_angles(jnp.asarray(padded), order.upper(), root_order.upper())
    angles = np.rad2deg(continuous_euler(np.asarray(angles, np.float64)[:n]))
    per_metre = 1.0 / UNITS[units]
    root_pos = np.asarray(j, np.float64)[:n, 0] * per_metre
    eulers = [angles[:, i] for i in range(angles.shape[1])]
    return _bvh_text(
        _export_nodes(), eulers, root_pos, per_metre, order.upper(), root_order.upper(), fps
    )


def _bvh_text(nodes, eulers, root_pos, per_metre, order, root_order, fps) -> str:
    children: dict[int, list[int]] = {}
    for i, (_, parent, _, _) in enumerate(nodes):
        children.setdefault(parent, []).append(i)
    lines = ["HIERARCHY"]
    fmt = lambda v: " ".join(f"{x:.6f}" for x in v)  # noqa: E731

    def emit(i: int, depth: int) -> None:
        name, parent, joint, _ = nodes[i]
        pad = "  " * depth
        offset = (
            np.zeros(3) if joint is None or parent < 0 else topo.TARGET_OFFSETS[joint] * per_metre
        )
        lines.append(f"{pad}{'ROOT' if parent < 0 else 'JOINT'} {name}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {fmt(offset)}")
        if parent < 0:
            rots = " ".join(f"{a.upper()}rotation" for a in root_order)
            lines.append(f"{pad}  CHANNELS 6 Xposition Yposition Zposition {rots}")
        else:
            lines.append(f"{pad}  CHANNELS 3 " + " ".join(f"{a.upper()}rotation" for a in order))
        for c in children.get(i, []):
            emit(c, depth + 1)
        if not children.get(i) and joint is not None:
            end = topo.RAW_OFFSETS[joint] * _LEAF_END.get(topo.JOINT_NAMES[joint], 0.05) * per_metre
            lines.extend(
                [f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET {fmt(end)}", f"{pad}  }}"]
            )
        lines.append(f"{pad}}}")

    emit(0, 0)
    num_frames = root_pos.shape[0]
    lines += ["MOTION", f"Frames: {num_frames}", f"Frame Time: {1.0 / fps:.8f}"]
    table = np.concatenate([root_pos] + eulers, axis=1)
    lines += [fmt(row) for row in table]
    return "\n".join(lines) + "\n"


def write_bvh(path: str | Path, text: str) -> None:
    """Write BVH text atomically."""
    io.write_text(path, text)
