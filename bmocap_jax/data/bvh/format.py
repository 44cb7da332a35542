"""The BVH text format: parse, read, format and write (hierarchy and MOTION block).

Euler channels are intrinsic in the listed order, in degrees; End Sites are nodes without
channels. Parsing raises DataError naming the source and the line at fault.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np

from bmocap_jax import fileio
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
            f"{source}: header declares {num_frames} frames x {num_channels} channels = "
            f"{expected} values, the file has {values.size} ({whole} whole frames); "
            "the file is truncated or malformed"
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


def format_bvh(bvh: Bvh) -> str:
    """BVH text of a hierarchy and its motion (offsets and values with 6 decimals)."""
    children: dict[int, list[int]] = {}
    for i, joint in enumerate(bvh.joints):
        children.setdefault(joint.parent, []).append(i)
    lines = [*bvh.comments, "HIERARCHY"]

    def numbers(values) -> str:
        return " ".join(f"{x:.6f}" for x in values)

    def emit(i: int, depth: int) -> None:
        joint, pad = bvh.joints[i], "  " * depth
        if joint.end_site:
            lines.extend(
                [f"{pad}End Site", f"{pad}{{", f"{pad}  OFFSET {numbers(joint.offset)}", f"{pad}}}"]
            )
            return
        lines.append(f"{pad}{'ROOT' if joint.parent < 0 else 'JOINT'} {joint.name}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {numbers(joint.offset)}")
        if joint.channels:
            lines.append(f"{pad}  CHANNELS {len(joint.channels)} {' '.join(joint.channels)}")
        for c in children.get(i, []):
            emit(c, depth + 1)
        lines.append(f"{pad}}}")

    emit(0, 0)
    lines += ["MOTION", f"Frames: {bvh.num_frames}", f"Frame Time: {bvh.frame_time:.8f}"]
    lines += [numbers(row) for row in bvh.motion]
    return "\n".join(lines) + "\n"


def write_bvh(path: str | Path, bvh: Bvh | str) -> None:
    """Write a `Bvh` (or BVH text) atomically."""
    fileio.write_text(path, bvh if isinstance(bvh, str) else format_bvh(bvh))
