"""Run metadata and JSONL metric logs."""

from __future__ import annotations

import importlib.metadata
import json
import platform
import subprocess
from pathlib import Path
from typing import Any

import jax
import numpy as np

from bmocap_jax import fileio

LIBRARIES = (
    "jax",
    "jaxlib",
    "flax",
    "optax",
    "orbax-checkpoint",
    "grain",
    "chex",
    "numpy",
    "scipy",
)


def library_versions() -> dict[str, str]:
    out = {}
    for name in LIBRARIES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def git_commit() -> str:
    """Commit of the package's own checkout, or 'unknown'."""
    repo = Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run_metadata(config: dict, seed: int) -> dict[str, Any]:
    return {
        "config": config,
        "seed": seed,
        "git_commit": git_commit(),
        "versions": library_versions(),
        "python": platform.python_version(),
        "backend": jax.default_backend(),
        "devices": jax.device_count(),
    }


def write_run_metadata(workdir: str | Path, config: dict, seed: int) -> None:
    fileio.write_json(Path(workdir) / "run.json", run_metadata(config, seed))


def _plain(value):
    if isinstance(value, (np.ndarray, np.generic, jax.Array)):
        arr = np.asarray(value)
        return arr.item() if arr.size == 1 else arr.tolist()
    return value


class JsonlLogger:
    """Appends one JSON object per line; each line is flushed on write."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115

    def log(self, record: dict[str, Any]) -> None:
        self._file.write(
            json.dumps({k: _plain(v) for k, v in record.items()}, sort_keys=True) + "\n"
        )
        self._file.flush()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> JsonlLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_jsonl(path: str | Path) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def truncate_jsonl(path: str | Path, step: int) -> None:
    """Drop log lines past `step` (written after the checkpoint a run resumes from)."""
    path = Path(path)
    if path.exists():
        records = [r for r in read_jsonl(path) if r.get("step", 0) <= step]
        fileio.write_text(path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
