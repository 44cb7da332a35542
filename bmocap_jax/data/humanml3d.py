"""Reading and writing the HumanML3D dataset layout; every missing or broken clip is reported
with its ID and reason, and all writers are atomic.
See docs/data_io.md#the-humanml3d-dataset-layout-datahumanml3dpy.
"""

from __future__ import annotations

import csv
import dataclasses
import io as _io
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from bmocap_jax import fileio
from bmocap_jax.errors import DataError
from bmocap_jax.features.humanml3d import FEATURE_DIM
from bmocap_jax.skeleton.topology import NUM_JOINTS

JOINTS_DIR = "new_joints"
FEATURES_DIR = "new_joint_vecs"
TEXTS_DIR = "texts"
GROUPS_FILE = "groups.csv"
SPLITS = ("train", "val", "test", "train_val", "all")


@dataclasses.dataclass(frozen=True)
class Caption:
    """One caption line; start = end = 0 means the whole clip (times in seconds)."""

    text: str
    tokens: tuple[str, ...] = ()
    start: float = 0.0
    end: float = 0.0

    def to_line(self) -> str:
        return f"{self.text}#{' '.join(self.tokens)}#{self.start}#{self.end}"


@dataclasses.dataclass
class Clip:
    """A clip as loaded: any of joints, features, captions may be absent (None / empty)."""

    id: str
    joints: np.ndarray | None = None
    features: np.ndarray | None = None
    captions: tuple[Caption, ...] = ()
    group: str | None = None

    @property
    def num_frames(self) -> int:
        arr = self.features if self.features is not None else self.joints
        return 0 if arr is None else int(arr.shape[0])


@dataclasses.dataclass(frozen=True)
class Problem:
    """Why a clip could not be used."""

    id: str
    reason: str


@dataclasses.dataclass
class LoadResult:
    clips: list[Clip]
    problems: list[Problem]

    def summary(self, limit: int = 5) -> str:
        """One line per reason kind with a count and the first few IDs."""
        by_kind: dict[str, list[str]] = {}
        for p in self.problems:
            by_kind.setdefault(p.reason.split(":")[0], []).append(p.id)
        parts = [f"{len(self.clips)} clips loaded"]
        for kind, ids in by_kind.items():
            shown = ", ".join(ids[:limit]) + (" ..." if len(ids) > limit else "")
            parts.append(f"{len(ids)} {kind} ({shown})")
        return "; ".join(parts)


def _root(root: str | Path) -> Path:
    root = Path(root)
    if not root.is_dir():
        what = "is a file" if root.exists() else "does not exist"
        raise DataError(f"dataset folder {root} {what}; expected a folder in the HumanML3D layout")
    return root


def read_split(root: str | Path, split: str) -> list[str]:
    """IDs listed in ROOT/SPLIT.txt (blank lines skipped)."""
    path = _root(root) / f"{split}.txt"
    if not path.is_file():
        available = sorted(p.stem for p in Path(root).glob("*.txt"))
        raise DataError(
            f"split file {path} not found (split files here: {', '.join(available) or 'none'})"
        )
    return [line.strip() for line in path.read_text().splitlines() if line.strip()]


def write_split(root: str | Path, split: str, ids: Iterable[str]) -> None:
    fileio.write_text(Path(root) / f"{split}.txt", "".join(f"{i}\n" for i in ids))


def _float_or_zero(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        return 0.0
    return 0.0 if math.isnan(value) else value


def parse_caption_line(line: str, where: str = "") -> Caption:
    """'caption#tokens#start#end' -> Caption (NaN or missing times read as 0)."""
    parts = line.rstrip("\n").split("#")
    if not parts[0].strip():
        raise DataError(f"{where}: empty caption")
    tokens = tuple(parts[1].split()) if len(parts) > 1 else ()
    start = _float_or_zero(parts[2]) if len(parts) > 2 else 0.0
    end = _float_or_zero(parts[3]) if len(parts) > 3 else 0.0
    return Caption(parts[0].strip(), tokens, start, end)


def read_captions(path: str | Path) -> tuple[Caption, ...]:
    path = Path(path)
    lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    return tuple(parse_caption_line(ln, f"{path}, line {i + 1}") for i, ln in enumerate(lines))


def write_captions(path: str | Path, captions: Sequence[Caption]) -> None:
    fileio.write_text(path, "".join(c.to_line() + "\n" for c in captions))


MAX_ABS_VALUE = 1e4  # |value| bound of joints (m) and features: 10 km, far past any real clip


def _check_array(
    arr: np.ndarray, expected_tail: tuple[int, ...], path: Path, min_frames: int
) -> np.ndarray:
    if arr.ndim != 1 + len(expected_tail) or tuple(arr.shape[1:]) != expected_tail:
        want = "(T, " + ", ".join(map(str, expected_tail)) + ")"
        raise DataError(f"{path}: shape {tuple(arr.shape)}, expected {want}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise DataError(f"{path}: dtype {arr.dtype}, expected floating point")
    if arr.shape[0] < min_frames:
        raise DataError(f"{path}: {arr.shape[0]} frames, fewer than the {min_frames} needed")
    bad = ~np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1)
    if bad.any():
        frames = np.flatnonzero(bad)
        raise DataError(
            f"{path}: non-finite values in {bad.sum()} frames (first: {frames[:5].tolist()})"
        )
    huge = (np.abs(arr.reshape(arr.shape[0], -1)) > MAX_ABS_VALUE).any(axis=1)
    if huge.any():
        frames = np.flatnonzero(huge)
        raise DataError(
            f"{path}: values beyond ±{MAX_ABS_VALUE:g} (metres, or feature units) in {huge.sum()} "
            f"frames (first: {frames[:5].tolist()}); no human motion has them"
        )
    return arr.astype(np.float32, copy=False)


def _read_npy(path: Path) -> np.ndarray:
    """One open, one read into a fresh writable array. The header's shape and dtype must account
    for exactly the bytes the file holds, so a forged header can never make the reader allocate
    more than the file's size; object (pickled) arrays are refused."""
    fmt = np.lib.format
    with open(path, "rb") as f:
        version = fmt.read_magic(f)
        read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
        shape, fortran, dtype = read(f, max_header_size=10_000)
        if dtype.hasobject:
            raise DataError(f"{path}: unreadable (an object array: pickles are never loaded)")
        size = os.fstat(f.fileno()).st_size - f.tell()
        need = int(np.prod(shape, dtype=object)) * dtype.itemsize
        if need != size:
            raise DataError(
                f"{path}: its header declares an array of shape {tuple(shape)} ({need} bytes) "
                f"but the file holds {size} bytes after it (truncated or damaged)"
            )
        arr = np.empty(shape, dtype, order="F" if fortran else "C")
        if need and f.readinto(memoryview(arr.reshape(-1, order="A")).cast("B")) != need:
            raise DataError(f"{path}: shorter than its size when read (changed while read)")
    return arr


def load_npy(path: Path) -> np.ndarray:
    """The array of a .npy file; missing (or a folder), unreadable, inconsistent with its own
    header, or pickled is a DataError."""
    path = fileio.check_file(path)
    try:
        return _read_npy(path)
    except DataError:
        raise
    except Exception as exc:  # noqa: BLE001 - any reader failure is a data problem
        raise DataError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from exc


def load_features(root: str | Path, clip_id: str, min_frames: int = 1) -> np.ndarray:
    """(T, 263) float32 features of one clip, validated."""
    return load_feature_file(Path(root) / FEATURES_DIR / f"{clip_id}.npy", min_frames)


def load_feature_file(path: str | Path, min_frames: int = 1) -> np.ndarray:
    """(T, 263) features from any .npy file, validated (shape, dtype, frames, finite)."""
    path = Path(path)
    return _check_array(load_npy(path), (FEATURE_DIM,), path, min_frames)


def load_joints(root: str | Path, clip_id: str, min_frames: int = 1) -> np.ndarray:
    """(T, 22, 3) float32 joints of one clip, validated."""
    path = Path(root) / JOINTS_DIR / f"{clip_id}.npy"
    return _check_array(load_npy(path), (NUM_JOINTS, 3), path, min_frames)


def validate_joints(arr: np.ndarray, where: str, min_frames: int = 2) -> np.ndarray:
    """Check a joints array given by a user: (T, 22, 3) or (N, T, 22, 3), finite."""
    arr = np.asarray(arr)
    if arr.ndim not in (3, 4) or arr.shape[-2:] != (NUM_JOINTS, 3):
        raise DataError(f"{where}: shape {arr.shape}, expected (T, 22, 3) or (N, T, 22, 3)")
    if arr.ndim == 3:
        return _check_array(arr, (NUM_JOINTS, 3), Path(where), min_frames)
    if arr.ndim == 4:
        return np.stack(
            [
                _check_array(a, (NUM_JOINTS, 3), Path(f"{where}[{i}]"), min_frames)
                for i, a in enumerate(arr)
            ]
        )
    raise DataError(f"{where}: shape {arr.shape}, expected (T, 22, 3) or (N, T, 22, 3)")


def validate_features(arr: np.ndarray, where: str, min_frames: int = 1) -> np.ndarray:
    """Check a features array given by a user: (T, 263) or (N, T, 263), finite."""
    arr = np.asarray(arr)
    if arr.ndim not in (2, 3) or arr.shape[-1] != FEATURE_DIM:
        raise DataError(
            f"{where}: shape {arr.shape}, expected (T, {FEATURE_DIM}) or (N, T, {FEATURE_DIM})"
        )
    if arr.ndim == 2:
        return _check_array(arr, (FEATURE_DIM,), Path(where), min_frames)
    if arr.ndim == 3:
        return np.stack(
            [
                _check_array(a, (FEATURE_DIM,), Path(f"{where}[{i}]"), min_frames)
                for i, a in enumerate(arr)
            ]
        )
    raise DataError(
        f"{where}: shape {arr.shape}, expected (T, {FEATURE_DIM}) or (N, T, {FEATURE_DIM})"
    )


def load_mean_std(root: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Mean.npy and Std.npy of a dataset root, each (263,) float32; std must be positive."""
    root = _root(root)
    mean = load_npy(root / "Mean.npy").astype(np.float32)
    std = load_npy(root / "Std.npy").astype(np.float32)
    for name, arr in (("Mean.npy", mean), ("Std.npy", std)):
        if arr.shape != (FEATURE_DIM,):
            raise DataError(f"{root / name}: shape {arr.shape}, expected ({FEATURE_DIM},)")
        if not np.isfinite(arr).all():
            raise DataError(f"{root / name}: non-finite values")
    if (std <= 0).any():
        raise DataError(f"{root / 'Std.npy'}: {(std <= 0).sum()} entries are not positive")
    return mean, std


def write_mean_std(root: str | Path, mean: np.ndarray, std: np.ndarray) -> None:
    fileio.save_npy(Path(root) / "Mean.npy", np.asarray(mean, np.float32))
    fileio.save_npy(Path(root) / "Std.npy", np.asarray(std, np.float32))


def read_groups(root: str | Path) -> dict[str, str]:
    """ROOT/groups.csv as {id: group}; {} when the file does not exist."""
    path = Path(root) / GROUPS_FILE
    if not path.is_file():
        return {}
    groups = {}
    for i, row in enumerate(csv.reader(path.read_text().splitlines())):
        if not row or (i == 0 and row[0] == "id"):
            continue
        if len(row) < 2:
            raise DataError(f"{path}, line {i + 1}: expected 'id,group'")
        groups[row[0]] = row[1]
    return groups


def write_groups(root: str | Path, groups: dict[str, str]) -> None:
    buf = _io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["id", "group"])
    for clip_id in sorted(groups):
        writer.writerow([clip_id, groups[clip_id]])
    fileio.write_text(Path(root) / GROUPS_FILE, buf.getvalue())


def write_clip(
    root: str | Path,
    clip_id: str,
    joints: np.ndarray | None = None,
    features: np.ndarray | None = None,
    captions: Sequence[Caption] | None = None,
) -> None:
    """Write whichever parts are given, each file atomically."""
    root = Path(root)
    if joints is not None:
        fileio.save_npy(root / JOINTS_DIR / f"{clip_id}.npy", np.asarray(joints, np.float32))
    if features is not None:
        fileio.save_npy(root / FEATURES_DIR / f"{clip_id}.npy", np.asarray(features, np.float32))
    if captions:
        write_captions(root / TEXTS_DIR / f"{clip_id}.txt", captions)


def load_clips(
    root: str | Path,
    ids: Sequence[str],
    *,
    features: bool = True,
    joints: bool = False,
    captions: bool = False,
    min_frames: int = 1,
    max_frames: int | None = None,
) -> LoadResult:
    """Load the listed clips; collect (never raise) per-clip problems.

    A clip is skipped, with a reported reason, when a requested file is missing or broken, when
    it has fewer than `min_frames` feature frames, or (with `max_frames`) too many.
    """
    root = _root(root)
    groups = read_groups(root)
    clips, problems = [], []
    for clip_id in ids:
        try:
            feats = load_features(root, clip_id) if features else None
            jnts = load_joints(root, clip_id) if joints else None
            n = feats.shape[0] if feats is not None else (jnts.shape[0] if jnts is not None else 0)
            if (features or joints) and n < min_frames:
                problems.append(Problem(clip_id, f"too short: {n} frames < {min_frames}"))
                continue
            if max_frames is not None and n > max_frames:
                problems.append(Problem(clip_id, f"too long: {n} frames > {max_frames}"))
                continue
            caps = ()
            if captions:
                path = root / TEXTS_DIR / f"{clip_id}.txt"
                if not path.is_file():
                    problems.append(Problem(clip_id, f"missing captions: {path}"))
                    continue
                caps = read_captions(path)
            clips.append(Clip(clip_id, jnts, feats, caps, groups.get(clip_id)))
        except DataError as exc:
            kind = "missing" if "file not found" in str(exc) else "broken"
            problems.append(Problem(clip_id, f"{kind}: {exc}"))
    return LoadResult(clips, problems)


def load_split(root: str | Path, split: str, **kwargs) -> LoadResult:
    """`load_clips` over the IDs of ROOT/SPLIT.txt."""
    return load_clips(root, read_split(root, split), **kwargs)


def available_ids(root: str | Path, folder: str = FEATURES_DIR) -> list[str]:
    """IDs that have a file in ROOT/FOLDER, sorted."""
    return sorted(p.stem for p in (_root(root) / folder).glob("*.npy"))
