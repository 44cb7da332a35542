"""The BVH text format: parse, read, format and write (hierarchy and MOTION block).

Euler channels are intrinsic in the listed order, in degrees; End Sites are nodes without
channels. Parsing raises DataError naming the source and the line at fault, and checks the
hierarchy and motion sizes against `limits.BvhLimits` before building them.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import re
from pathlib import Path

import numpy as np

from bmocap_jax import fileio
from bmocap_jax.data.bvh.limits import DEFAULT_LIMITS, BvhLimits, check_count
from bmocap_jax.errors import DataError

AXIS_LETTERS = ("x", "y", "z")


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
_MAX_CHANNELS = 6  # X/Y/Z position and rotation, each at most once
# No OFFSET or MOTION value of a real file comes near this (1e9 km in mm, 3e6 turns in
# degrees); larger ones would overflow float32 on the way through the importer.
MAX_ABS_VALUE = 1e9
_MAX_CHARS_PER_VALUE = 64  # a MOTION value with its spacing (real files: 8 to 12)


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
            value = float(tok)
        except ValueError:
            raise DataError(
                f"{self.source}, line {line}: expected a number for {what}, found {tok!r}"
            ) from None
        if not math.isfinite(value):
            raise DataError(f"{self.source}, line {line}: non-finite {what}: {tok!r}")
        if abs(value) > MAX_ABS_VALUE:
            raise DataError(
                f"{self.source}, line {line}: {what} is {tok}, beyond +-{MAX_ABS_VALUE:g}"
            )
        return value


def _channels(tokens: _Tokens, name: str) -> tuple[str, ...]:
    """The 'CHANNELS n c1 .. cn' of joint `name` (CHANNELS already read)."""
    line = tokens.line()
    count = tokens.number(f"channel count of {name}")
    if count != int(count) or not 0 <= count <= _MAX_CHANNELS:
        raise DataError(
            f"{tokens.source}, line {line}: bad channel count {count:g} for joint {name!r} "
            f"(0 to {_MAX_CHANNELS})"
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
    return channels


def _parse_hierarchy(tokens: _Tokens, limits: BvhLimits) -> tuple[list[BvhJoint], int]:
    """The joints after 'ROOT' (file order, parents first) and the number of channels.

    Iterative (an explicit stack of open joints): no hierarchy can reach Python's recursion
    limit; the depth and node count are checked before each node is added.
    """
    joints: list[BvhJoint] = []
    open_joints: list[tuple[int, str]] = []  # (index, name) from the root down
    start = 0

    def add(joint: BvhJoint, line: int) -> None:
        where = f"{tokens.source}, line {line}"
        check_count(where, "the number of hierarchy nodes", len(joints) + 1, "max_joints", limits)
        check_count(where, "the hierarchy depth", len(open_joints) + 1, "max_depth", limits)
        joints.append(joint)

    def open_joint(name: str, parent: int, line: int) -> None:
        nonlocal start
        tokens.expect("{")
        tokens.expect("OFFSET")
        offset = np.array([tokens.number(f"OFFSET of {name}") for _ in range(3)], np.float64)
        channels: tuple[str, ...] = ()
        if (tokens.peek() or "").upper() == "CHANNELS":
            tokens.next("CHANNELS")
            channels = _channels(tokens, name)
        add(BvhJoint(name, parent, offset, channels, start), line)
        open_joints.append((len(joints) - 1, name))
        start += len(channels)

    open_joint(tokens.next("root name"), -1, tokens.line())
    while open_joints:
        index, name = open_joints[-1]
        line = tokens.line()
        tok = tokens.next(f"'}}' closing joint {name!r}")
        upper = tok.upper()
        if tok == "}":
            open_joints.pop()
        elif upper == "JOINT":
            open_joint(tokens.next("joint name"), index, line)
        elif upper == "END":
            tokens.expect("Site")
            tokens.expect("{")
            tokens.expect("OFFSET")
            end_offset = np.array(
                [tokens.number(f"End Site OFFSET of {name}") for _ in range(3)], np.float64
            )
            tokens.expect("}")
            add(BvhJoint(f"{name}_End", index, end_offset, (), start, end_site=True), line)
        else:
            raise DataError(
                f"{tokens.source}, line {line}: unexpected {tok!r} inside joint {name!r}"
            )
    return joints, start


def hierarchy_depth(parents: list[int], source: str = "<string>") -> int:
    """Nesting levels of a hierarchy given parents-first (the root alone: 1)."""
    depth: list[int] = []
    for k, p in enumerate(parents):
        if not (p == -1 if k == 0 else 0 <= p < k):
            raise DataError(f"{source}: joint {k} must come after its parent, the root first")
        depth.append(1 if p < 0 else depth[p] + 1)
    return max(depth, default=0)


def check_bvh(bvh: Bvh, limits: BvhLimits | None = None) -> None:
    """Raise DataError unless `bvh` is within `limits` and consistent (channels, frame time)."""
    limits = limits or DEFAULT_LIMITS
    src = bvh.source
    check_count(src, "the number of hierarchy nodes", len(bvh.joints), "max_joints", limits)
    check_count(src, "the hierarchy depth", hierarchy_depth(bvh.parents, src), "max_depth", limits)
    num_channels = sum(len(j.channels) for j in bvh.joints)
    if bvh.motion.ndim != 2 or bvh.motion.shape[1] != num_channels:
        raise DataError(
            f"{src}: motion of shape {bvh.motion.shape}, expected (frames, {num_channels})"
        )
    check_count(
        src, "frames x hierarchy nodes", bvh.num_frames * len(bvh.joints), "max_values", limits
    )
    _check_frame_time(bvh.frame_time, src)
    if bvh.num_frames < 1:
        raise DataError(f"{src}: no frames")
    _check_motion_values(bvh.joints, bvh.motion, src)
    offsets = np.stack([j.offset for j in bvh.joints]) if bvh.joints else np.zeros((0, 3))
    if not (np.isfinite(offsets).all() and np.abs(offsets).max(initial=0) <= MAX_ABS_VALUE):
        raise DataError(f"{src}: non-finite or huge OFFSET values (beyond +-{MAX_ABS_VALUE:g})")


def _check_motion_values(joints: list[BvhJoint], motion: np.ndarray, source: str) -> None:
    """DataError naming the first non-finite or huge value's frame, joint and channel."""
    bad = ~(np.abs(motion) <= MAX_ABS_VALUE)  # NaN too
    if not bad.any():
        return
    frame, col = (int(i) for i in np.argwhere(bad)[0])
    owner = [j for j in joints if j.channel_start <= col < j.channel_start + len(j.channels)]
    where = f"column {col + 1}"
    if owner:
        where = f"{owner[0].name} {owner[0].channels[col - owner[0].channel_start]}"
    value = motion[frame, col]
    raise DataError(
        f"{source}: {'huge' if np.isfinite(value) else 'non-finite'} value {value:g} in the "
        f"MOTION data (frame {frame + 1}, {where}; values must be finite and within "
        f"+-{MAX_ABS_VALUE:g})"
    )


def _check_frame_time(frame_time: float, source: str) -> None:
    if not (math.isfinite(frame_time) and frame_time > 0 and math.isfinite(1.0 / frame_time)):
        raise DataError(
            f"{source}: Frame Time must be a finite positive number of seconds, got {frame_time}"
        )


def parse_bvh(text: str, source: str = "<string>", *, limits: BvhLimits | None = None) -> Bvh:
    """Parse BVH text; raises DataError naming `source` and the line or limit at fault.

    `limits` (default DEFAULT_LIMITS) bounds the hierarchy's nodes and depth and the motion's
    frames x nodes, checked before anything that large is built.
    """
    limits = limits or DEFAULT_LIMITS
    match = re.search(r"^\s*MOTION\s*$", text, re.MULTILINE)
    if match is None:
        raise DataError(f"{source}: no MOTION section (is this a BVH file?)")
    head, body = text[: match.start()], text[match.end() :]
    comments = tuple(ln.strip() for ln in head.splitlines() if ln.strip().startswith(("#", "//")))
    head = "\n".join("" if ln.strip().startswith(("#", "//")) else ln for ln in head.splitlines())
    tokens = _Tokens(head, source)
    tokens.expect("HIERARCHY")
    tokens.expect("ROOT")
    joints, num_channels = _parse_hierarchy(tokens, limits)
    if tokens.peek() is not None:
        extra = tokens.peek()
        hint = " (several ROOTs are not supported)" if extra.upper() == "ROOT" else ""
        raise DataError(
            f"{source}, line {tokens.line()}: unexpected {extra!r} after the hierarchy{hint}"
        )
    counts = collections.Counter(j.name for j in joints)
    if len(counts) != len(joints):
        dup = sorted(n for n, c in counts.items() if c > 1)
        raise DataError(f"{source}: duplicate joint names {dup}")
    frames_m = re.search(r"Frames\s*:\s*(\d+)", body)
    time_m = re.search(r"Frame\s+Time\s*:\s*(\S+)", body)
    if frames_m is None or time_m is None:
        raise DataError(f"{source}: MOTION section lacks 'Frames:' or 'Frame Time:'")
    declared = float(frames_m.group(1))  # a float first: any number of digits is safe
    what = f"frames x hierarchy nodes ({frames_m.group(1)[:20]} x {len(joints)})"
    check_count(source, what, declared * len(joints), "max_values", limits)
    num_frames = int(frames_m.group(1))
    try:
        frame_time = float(time_m.group(1))
    except ValueError:
        raise DataError(f"{source}: Frame Time is not a number: {time_m.group(1)!r}") from None
    _check_frame_time(frame_time, source)
    values_text = body[time_m.end() :]
    expected = num_frames * num_channels
    if len(values_text) > _MAX_CHARS_PER_VALUE * expected + 4096:  # before splitting it
        raise DataError(
            f"{source}: the MOTION data has {len(values_text)} characters, far more than "
            f"{num_frames} frames x {num_channels} channels need; the file is malformed"
        )
    try:
        values = np.array(values_text.split(), dtype=np.float64)
    except ValueError as exc:
        raise DataError(f"{source}: non-numeric value in the MOTION data ({exc})") from None
    if values.size != expected:
        whole = values.size // num_channels if num_channels else 0
        raise DataError(
            f"{source}: header declares {num_frames} frames x {num_channels} channels = "
            f"{expected} values, the file has {values.size} ({whole} whole frames); "
            "the file is truncated or malformed"
        )
    if num_frames < 1:
        raise DataError(f"{source}: no frames")
    motion = values.reshape(num_frames, num_channels)
    _check_motion_values(joints, motion, source)
    return Bvh(joints, motion, frame_time, source, comments)


def read_bvh(path: str | Path, *, limits: BvhLimits | None = None) -> Bvh:
    """Read and parse a BVH file (`limits`: see `parse_bvh`)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise DataError(f"{path}: unreadable ({exc})") from exc
    return parse_bvh(text, str(path), limits=limits)


def format_bvh(bvh: Bvh) -> str:
    """BVH text of a hierarchy and its motion (offsets and values with 6 decimals)."""
    children: dict[int, list[int]] = {}
    for i, joint in enumerate(bvh.joints):
        children.setdefault(joint.parent, []).append(i)
    lines = [*bvh.comments, "HIERARCHY"]

    def numbers(values) -> str:
        return " ".join(f"{x:.6f}" for x in values)

    todo: list[tuple[int, int, bool]] = [(0, 0, False)]  # (node, depth, closing?): no recursion
    while todo:
        i, depth, closing = todo.pop()
        joint, pad = bvh.joints[i], "  " * depth
        if closing:
            lines.append(f"{pad}}}")
        elif joint.end_site:
            lines.extend(
                [f"{pad}End Site", f"{pad}{{", f"{pad}  OFFSET {numbers(joint.offset)}", f"{pad}}}"]
            )
        else:
            lines.append(f"{pad}{'ROOT' if joint.parent < 0 else 'JOINT'} {joint.name}")
            lines.append(f"{pad}{{")
            lines.append(f"{pad}  OFFSET {numbers(joint.offset)}")
            if joint.channels:
                lines.append(f"{pad}  CHANNELS {len(joint.channels)} {' '.join(joint.channels)}")
            todo.append((i, depth, True))
            todo.extend((c, depth + 1, False) for c in reversed(children.get(i, [])))
    # 8 decimals as most files; below 1e-4 s (10 kHz) an exponent keeps the time non-zero.
    ft = bvh.frame_time
    time_text = f"{ft:.8f}" if ft >= 1e-4 else f"{ft:.8e}"
    lines += ["MOTION", f"Frames: {bvh.num_frames}", f"Frame Time: {time_text}"]
    lines += [numbers(row) for row in bvh.motion]
    return "\n".join(lines) + "\n"


def write_bvh(path: str | Path, bvh: Bvh | str) -> None:
    """Write a `Bvh` (or BVH text) atomically."""
    fileio.write_text(path, bvh if isinstance(bvh, str) else format_bvh(bvh))
