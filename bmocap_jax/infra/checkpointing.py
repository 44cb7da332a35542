"""One orbax CheckpointManager per run: train state + data-iterator state + config, together.

Saves are synchronous (a returned `save` is on disk and complete; orbax writes to a temporary
folder and renames it). Restores go onto an abstract target (`jax.eval_shape` of the state,
optionally carrying shardings), so a checkpoint written on N devices restores on M.

A checkpoint that cannot be read (truncated or overwritten files, missing items, another model's
state) is a DataError naming its folder and the damaged file where it can be told; a workdir of
another kind than the one asked for says what it is (`open_trained`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from bmocap_jax import fileio
from bmocap_jax.configs import base as config_base
from bmocap_jax.errors import DataError

RUN_FILE = "run.json"
EVALUATOR_FILE = "evaluator.json"  # an evaluator folder (interop.t2m_evaluator)
T2MGPT_FILE = "t2mgpt.json"  # a converted T2M-GPT folder (interop.t2mgpt)
# JSON files of one checkpoint step: the step's own metadata and each item's
_JSON_FILES = ("_CHECKPOINT_METADATA", "state/_METADATA", "config/metadata", "data/metadata")
# What reading a damaged checkpoint raises inside orbax and tensorstore (tensorstore's errors are
# ValueErrors); TypeError and AttributeError count only when a damaged file is found (_diagnose).
_READ_ERRORS = (OSError, ValueError, KeyError)
_MAYBE_READ_ERRORS = (TypeError, AttributeError)


def _save_replicated_arrays_whole() -> None:
    """Replicated arrays are saved whole by one replica. Orbax's default on CPU splits each
    across its replicas with a compiled slice per array shape (measured: 8.3 s for the first
    save of a 60-array state replicated on 4 devices, 0.4 s whole); on GPU orbax saves whole
    itself. Speed only: where this orbax lacks the module, its default stays."""
    try:
        from orbax.checkpoint._src.metadata import array_metadata_store
    except ImportError:
        return
    handler = ocp.type_handlers.ArrayHandler(
        use_replica_parallel=False, array_metadata_store=array_metadata_store.Store()
    )
    ocp.type_handlers.register_type_handler(jax.Array, handler, override=True)


_save_replicated_arrays_whole()


def abstract_like(tree, sharding=None):
    """ShapeDtypeStructs of `tree` (arrays or ShapeDtypeStructs), with `sharding` if given."""

    def leaf(x):
        s = sharding if sharding is not None else getattr(x, "sharding", None)
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s)

    return jax.tree.map(leaf, tree)


class Checkpointer:
    """Thin wrapper over `ocp.CheckpointManager` with items 'state', 'data' and 'config'."""

    def __init__(self, directory: str | Path, max_to_keep: int | None = 2):
        self.directory = Path(directory).absolute()
        if self.directory.exists() and not self.directory.is_dir():
            raise DataError(f"{self.directory}: is a file, expected a checkpoint folder")
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False
        )
        # what orbax logs about damaged step metadata is held back: a read of that step reports
        # it in its DataError, and close() logs the rest
        self._held: list[logging.LogRecord] = []
        try:
            with _absl_errors(self._held):
                self._manager = ocp.CheckpointManager(self.directory, options=options)
        except OSError as exc:
            raise DataError(
                f"{self.directory}: cannot open the checkpoint folder "
                f"({fileio.os_error_reason(exc)})"
            ) from exc

    def latest_step(self) -> int | None:
        with _absl_errors(self._held):
            return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        with _absl_errors(self._held):
            return list(self._manager.all_steps())

    def save(
        self, step: int, state: Any, data_state: dict | None = None, config: dict | None = None
    ) -> None:
        args = {"state": ocp.args.StandardSave(state)}
        args["data"] = ocp.args.JsonSave(data_state or {})
        args["config"] = ocp.args.JsonSave(config or {})
        try:
            self._manager.save(int(step), args=ocp.args.Composite(**args), force=True)
            self._manager.wait_until_finished()
        except OSError as exc:
            raise DataError(
                f"{self.directory}: cannot save the checkpoint of step {step} "
                f"({fileio.os_error_reason(exc)})"
            ) from exc

    def restore(self, abstract_state: Any, step: int | None = None) -> tuple[Any, dict, dict]:
        """(state, data_state, config) of `step` (latest by default)."""
        step = self._step(step)
        restored = self._read(
            step,
            state=ocp.args.StandardRestore(abstract_state),
            data=ocp.args.JsonRestore(),
            config=ocp.args.JsonRestore(),
        )
        return (
            restored.state,
            self._mapping(restored.data, step, "data"),
            self._mapping(restored.config, step, "config"),
        )

    def read_config(self, step: int | None = None) -> dict:
        """The saved config alone (no state restore)."""
        step = self._step(step)
        restored = self._read(step, config=ocp.args.JsonRestore())
        return self._mapping(restored.config, step, "config")

    def _step(self, step: int | None) -> int:
        step = self.latest_step() if step is None else step
        if step is None:
            raise DataError(f"no checkpoint in {self.directory}")
        if step not in self.all_steps():
            have = ", ".join(map(str, self.all_steps()))
            raise DataError(f"{self.directory}: no checkpoint of step {step} (steps: {have})")
        return step

    def _read(self, step: int, **items):
        _drop_stray_callbacks()
        logged: list[logging.LogRecord] = []
        try:
            with _absl_errors(logged):
                restored = self._manager.restore(step, args=ocp.args.Composite(**items))
        except _READ_ERRORS + _MAYBE_READ_ERRORS as exc:
            folder = str(self.directory / str(step))
            about = [r for r in self._held if folder in r.getMessage()]
            self._held = [r for r in self._held if r not in about]  # told by the DataError
            damaged = _diagnose(self.directory / str(step))
            if not damaged and isinstance(exc, _MAYBE_READ_ERRORS):
                raise
            detail = _tensorstore_summary(exc) or _first_line(exc)
            if damaged:
                detail += "; damaged files: " + ", ".join(damaged)
            elif "structure" in detail.lower():
                detail += " (the checkpoint holds another model's state)"
            elif logged or about:
                orbax_says = (logged + about)[0].getMessage().split(", file content")[0]
                detail += "; " + _shorten(orbax_says)
            raise self._damaged(step, detail) from exc
        self._held += logged  # logged at close(): orbax got over them
        return restored

    def _damaged(self, step: int, detail: str) -> DataError:
        folder = self.directory / str(step)
        steps = self.all_steps()
        earlier = [s for s in steps if s < step]
        fix = (
            f"delete {folder} to fall back to step {max(earlier)}, or train again"
            if earlier and step == max(steps)
            else "train again (or restore the folder from a backup)"
        )
        return DataError(f"{folder}: checkpoint of step {step} is damaged or unreadable "
                         f"({detail}); {fix}")

    def _mapping(self, value, step: int, item: str) -> dict:
        if value is None:
            return {}
        if not isinstance(value, Mapping):
            raise self._damaged(
                step, f"{item}/metadata holds a {type(value).__name__}, expected a JSON object"
            )
        return dict(value)

    def close(self) -> None:
        self._manager.close()
        held, self._held = self._held, []
        seen = set()
        for record in held:
            if record.getMessage() not in seen:
                seen.add(record.getMessage())
                logging.getLogger("absl").handle(record)

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@contextlib.contextmanager
def _absl_errors(held: list[logging.LogRecord]) -> Iterator[None]:
    """Append the errors orbax logs inside the block to `held` instead of printing them (they
    repeat, without saying which step, what a failed read reports)."""
    logger = logging.getLogger("absl")

    def hold(record: logging.LogRecord) -> bool:
        if record.levelno >= logging.ERROR:
            held.append(record)
            return False
        return True

    logger.addFilter(hold)
    try:
        yield
    finally:
        logger.removeFilter(hold)


def _drop_stray_callbacks() -> None:
    """When a restore fails, the reads orbax still had in flight finish on tensorstore's threads
    and find orbax's event loop closed; each would print a 'RuntimeError: Event loop is closed'
    traceback (through sys.unraisablehook), before and after the error itself. Drop those, and
    only those, from the first read on."""
    hook = sys.unraisablehook
    if getattr(hook, "_bmocap_drops_closed_loop", False):
        return

    def drop_closed_loop(unraisable) -> None:
        exc = unraisable.exc_value
        if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
            return
        hook(unraisable)

    drop_closed_loop._bmocap_drops_closed_loop = True
    sys.unraisablehook = drop_closed_loop


def _diagnose(folder: Path) -> list[str]:
    """'NAME (what is wrong)' for each JSON metadata file of a checkpoint step that is not a
    JSON object."""
    out = []
    for name in _JSON_FILES:
        path = folder / name
        if not path.is_file():
            continue
        try:
            value = json.loads(path.read_bytes().decode("utf-8"))
        except UnicodeDecodeError:
            out.append(f"{name} (not UTF-8 text)")
            continue
        except ValueError:
            out.append(f"{name} (not valid JSON)")
            continue
        except OSError as exc:
            out.append(f"{name} ({fileio.os_error_reason(exc)})")
            continue
        if not isinstance(value, Mapping):
            out.append(f"{name} (a JSON {type(value).__name__}, not an object)")
    return out


def _tensorstore_summary(exc: BaseException) -> str | None:
    """A short form of tensorstore's long errors: the error code and the array it read."""
    text = str(exc)
    if not isinstance(exc, ValueError) or "OCDBT" not in text and "driver" not in text:
        return None
    code = text.split(":", 1)[0].strip()
    array = re.search(r'Error reading "([^"]+?)/\.zarray"', text)
    where = f" reading {array.group(1)}" if array else ""
    return f"the array files in state/ cannot be read: {code}{where}"


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return _shorten(f"{type(exc).__name__}: {text[0].rstrip(':') if text else ''}")


def _shorten(text: str, limit: int = 300) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


# --------------------------------------------------------------------------------------------
# What a folder is


def describe_folder(path: str | Path) -> str | None:
    """What kind of workdir or model folder `path` is ('a tokenizer workdir', 'an evaluator
    folder (evaluator.json)', ...), from the file that marks a model folder, its run.json or
    its latest checkpoint's config; None when it cannot be told."""
    found = _folder_kind(Path(path))
    return None if found is None else found[1]


def _folder_kind(path: Path) -> tuple[str, str] | None:
    if (path / EVALUATOR_FILE).is_file():
        return "evaluator folder", "an evaluator folder (evaluator.json)"
    if (path / T2MGPT_FILE).is_file():
        return "t2mgpt folder", "a converted T2M-GPT folder (t2mgpt.json)"
    kind = kind_of(path)
    return None if kind is None else (kind, f"{config_base.article(kind)} {kind} workdir")


def kind_of(workdir: str | Path) -> str | None:
    """'tokenizer', 'trajectory', 'generator' or 'evaluator' for a training workdir, from its
    run.json, else from the config of its latest checkpoint (read as plain JSON); None when
    neither tells."""
    workdir = Path(workdir)
    run = _json_or_none(workdir / RUN_FILE)
    configs = [run.get("config") if isinstance(run, Mapping) else None]
    steps = sorted(
        (int(p.name), p) for p in _subfolders(workdir / "checkpoints") if p.name.isdigit()
    )
    if steps:
        configs.append(_json_or_none(steps[-1][1] / "config" / "metadata"))
    for config in configs:
        kind = config_base.detect_kind(config) if isinstance(config, Mapping) else None
        if kind is not None:
            return kind
    return None


def _json_or_none(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else None
    except (OSError, ValueError):
        return None


def _subfolders(path: Path) -> list[Path]:
    try:
        return [p for p in path.iterdir() if p.is_dir()]
    except OSError:
        return []


def open_trained(
    workdir: str | Path, what: str, command: str, folder: str = "checkpoints"
) -> Checkpointer:
    """The Checkpointer of a training workdir that holds at least one checkpoint; DataError
    naming the workdir, what it should hold and the command that makes it, otherwise (and what
    the folder is instead, when it is another kind of workdir or model folder)."""
    directory = Path(workdir) / folder
    expected = what.split()[0]  # 'generator' of 'generator (best_fid)'
    found = _folder_kind(Path(workdir))
    if found is not None and found[0] != expected:
        raise _wrong_kind(workdir, found[1], expected, command)
    if not directory.is_dir():
        raise DataError(
            f"{workdir}: no {what} checkpoints (expected {directory}); train with '{command}'"
        )
    ckpt = Checkpointer(directory)
    if ckpt.latest_step() is None:
        ckpt.close()
        raise DataError(f"{directory}: no checkpoint saved yet; train with '{command}'")
    if found is None and expected in config_base.kinds():
        try:  # no run.json, and the config did not read as plain JSON: orbax's read tells why
            kind = config_base.detect_kind(ckpt.read_config())
        except DataError:
            ckpt.close()
            raise
        if kind is not None and kind != expected:
            ckpt.close()
            raise _wrong_kind(
                workdir, f"{config_base.article(kind)} {kind} workdir", expected, command
            )
    return ckpt


def _wrong_kind(workdir, other: str, kind: str, command: str) -> DataError:
    return DataError(
        f"{workdir}: this is {other}, expected {config_base.article(kind)} {kind} workdir "
        f"(made by '{command}')"
    )
