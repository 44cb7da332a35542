"""One orbax CheckpointManager per run: train state + data-iterator state + config, together.

Saves are synchronous (a returned `save` is on disk and complete; orbax writes to a temporary
folder and renames it). Restores go onto an abstract target (`jax.eval_shape` of the state,
optionally carrying shardings), so a checkpoint written on N devices restores on M.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from bmocap_jax.errors import DataError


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
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False
        )
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def save(
        self, step: int, state: Any, data_state: dict | None = None, config: dict | None = None
    ) -> None:
        args = {"state": ocp.args.StandardSave(state)}
        args["data"] = ocp.args.JsonSave(data_state or {})
        args["config"] = ocp.args.JsonSave(config or {})
        self._manager.save(int(step), args=ocp.args.Composite(**args), force=True)
        self._manager.wait_until_finished()

    def restore(self, abstract_state: Any, step: int | None = None) -> tuple[Any, dict, dict]:
        """(state, data_state, config) of `step` (latest by default)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise DataError(f"no checkpoint in {self.directory}")
        restored = self._manager.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract_state),
                data=ocp.args.JsonRestore(),
                config=ocp.args.JsonRestore(),
            ),
        )
        return restored.state, dict(restored.data or {}), dict(restored.config or {})

    def read_config(self, step: int | None = None) -> dict:
        """The saved config alone (no state restore)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise DataError(f"no checkpoint in {self.directory}")
        restored = self._manager.restore(
            step, args=ocp.args.Composite(config=ocp.args.JsonRestore())
        )
        return dict(restored.config or {})

    def close(self) -> None:
        self._manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_trained(
    workdir: str | Path, what: str, command: str, folder: str = "checkpoints"
) -> Checkpointer:
    """The Checkpointer of a training workdir that holds at least one checkpoint; DataError
    naming the workdir, what it should hold and the command that makes it, otherwise."""
    directory = Path(workdir) / folder
    if not directory.is_dir():
        raise DataError(
            f"{workdir}: no {what} checkpoints (expected {directory}); train with '{command}'"
        )
    ckpt = Checkpointer(directory)
    if ckpt.latest_step() is None:
        ckpt.close()
        raise DataError(f"{directory}: no checkpoint saved yet; train with '{command}'")
    return ckpt
