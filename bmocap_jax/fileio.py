"""Atomic file writing: write to a temporary file in the same folder, then rename; and the checks
every reader makes before opening a file.

Nothing half-written is ever left behind: an interrupted write leaves either the old file or no
file, never a truncated one. Written files get the mode an ordinary `open()` would give them
(0666 less the umask; an existing file keeps its mode), not mkstemp's 0600. A path that cannot be
written (a folder, a parent that is a file, no permission) is a DataError naming it.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import io
import json
import os
import secrets
import stat
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from bmocap_jax.errors import DataError


def os_error_reason(exc: OSError) -> str:
    """A short, user-facing reason for an OSError (no errno numbers)."""
    if isinstance(exc, IsADirectoryError) or exc.errno == errno.EISDIR:
        return "is a directory, expected a file"
    if isinstance(exc, NotADirectoryError) or exc.errno == errno.ENOTDIR:
        return "a part of the path is a file, not a directory"
    if isinstance(exc, PermissionError):
        return "permission denied"
    if isinstance(exc, FileNotFoundError):
        return "no such file or directory"
    if isinstance(exc, FileExistsError):
        return "already exists (as a file, where a directory was expected)"
    if exc.errno == errno.ENOSPC:
        return "no space left on the device"
    if exc.errno == errno.EROFS:
        return "read-only file system"
    return (exc.strerror or str(exc)).rstrip(".").lower()


def check_file(path: str | os.PathLike, needed_by: str | None = None) -> Path:
    """`path` if it is an existing file; else a DataError saying it is missing or a directory."""
    path = Path(path)
    why = f" ({needed_by})" if needed_by else ""
    if path.is_dir():
        raise DataError(f"{path}: is a directory, expected a file{why}")
    if not path.is_file():
        raise DataError(f"{path}: file not found{why}")
    return path


def read_json(path: str | os.PathLike, needed_by: str | None = None) -> Any:
    """The parsed JSON of a file; missing, unreadable or invalid JSON is a DataError naming it."""
    path = check_file(path, needed_by)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: not a JSON file (not UTF-8 text: {exc.reason})") from exc
    except OSError as exc:
        raise DataError(f"{path}: cannot read it ({os_error_reason(exc)})") from exc
    try:
        return json.loads(text)
    except ValueError as exc:
        raise DataError(f"{path}: not valid JSON ({exc}); the file is damaged") from exc


def _check_writable_target(path: Path) -> None:
    if path.is_dir():
        raise DataError(f"{path}: is a directory, expected a file path to write")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise DataError(f"{path}: cannot write it ({parent} is a file, not a directory)")
            break


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` if the block succeeds."""
    path = Path(path)
    _check_writable_target(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise DataError(f"{path}: cannot write it ({_where(exc, path)})") from exc
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        try:
            os.chmod(tmp_path, _new_file_mode(path))  # mkstemp makes 0600
            os.replace(tmp_path, path)
        except OSError as exc:
            raise DataError(f"{path}: cannot write it ({_where(exc, path)})") from exc
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def _where(exc: OSError, path: Path) -> str:
    """'FILE: reason' for an OSError met while writing `path` (its temporary file is named by
    its folder)."""
    name = Path(os.fsdecode(exc.filename)) if exc.filename is not None else path.parent
    if name.name.startswith(f".{path.name}.") and name.suffix == ".tmp":
        name = name.parent
    return f"{name}: {os_error_reason(exc)}"


def _new_file_mode(path: Path) -> int:
    """The mode `open(path, 'w')` would leave: an existing file's own, else 0666 less the
    umask."""
    try:
        st = path.stat()
    except OSError:
        st = None
    if st is not None and stat.S_ISREG(st.st_mode):
        return stat.S_IMODE(st.st_mode)
    return 0o666 & ~current_umask()


def current_umask() -> int:
    """The process umask, read without changing it where the system allows (Linux
    /proc/self/status); else by setting and restoring it."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def npy_bytes(array: np.ndarray) -> bytes:
    """The bytes `np.save` writes for `array` (no pickles)."""
    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    return buf.getvalue()


def save_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    write_bytes(path, npy_bytes(array))


def write_many(files: Iterable[tuple[str | os.PathLike, bytes]]) -> None:
    """Write many files, each atomically as `write_bytes` does (same modes, same errors), with
    each folder checked and created once and the umask read once: for thousands of small files
    (a synthesis shard's clips) the per-file checks cost more than the writing."""
    folders: set[str] = set()
    new_mode = 0o666 & ~current_umask()
    for path, data in files:
        target = os.fspath(path)
        folder = os.path.dirname(target)
        if folder not in folders:
            _check_writable_target(Path(target))
            try:
                Path(folder or ".").mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise DataError(f"{target}: cannot write it ({_where(exc, Path(target))})") from exc
            folders.add(folder)
        _write_one(target, data, new_mode)


def _write_one(target: str, data: bytes, new_mode: int) -> None:
    # plain os calls on str paths: at thousands of small files per shard, pathlib and file
    # objects cost as much as the writing (0.14 -> 0.09 ms per file)
    folder, name = os.path.split(target)
    tmp = os.path.join(folder, f".{name}.{secrets.token_hex(6)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, new_mode)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
        except BaseException:
            os.close(fd)
            _unlink_quietly(tmp)
            raise
        os.close(fd)
        try:
            old = os.stat(target)
        except FileNotFoundError:
            old = None
        if old is not None and stat.S_ISDIR(old.st_mode):
            raise DataError(f"{target}: is a directory, expected a file path to write")
        if old is not None and stat.S_ISREG(old.st_mode):
            os.chmod(tmp, stat.S_IMODE(old.st_mode))  # an existing file keeps its mode
        os.replace(tmp, target)
    except OSError as exc:
        _unlink_quietly(tmp)
        raise DataError(f"{target}: cannot write it ({_where(exc, Path(target))})") from exc
    except DataError:
        _unlink_quietly(tmp)
        raise


def _unlink_quietly(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def save_tensors(
    path: str | os.PathLike, tensors: dict[str, np.ndarray], metadata: dict[str, str]
) -> None:
    """A safetensors file of float32 arrays, written atomically."""
    from safetensors.numpy import save_file

    tensors = {k: np.ascontiguousarray(v, np.float32) for k, v in tensors.items()}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)


def load_tensors(path: str | os.PathLike, needed_by: str) -> dict[str, np.ndarray]:
    """The arrays of a safetensors file; a missing or unreadable file is a DataError naming it."""
    from safetensors.numpy import load_file

    path = check_file(path, needed_by)
    try:
        return load_file(str(path))
    except Exception as exc:  # noqa: BLE001 - any reader failure is a data problem
        raise DataError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from exc


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
