"""JAX's multi-controller runtime: one process per host (or per GPU), the same jitted, sharded
programs in each, a global mesh over every process's devices.

`initialize` starts it from explicit arguments, from JAX_COORDINATOR_ADDRESS /
JAX_NUM_PROCESSES / JAX_PROCESS_ID, or from a cluster JAX detects itself (Slurm, Open MPI).
On CPU the collectives go through gloo (JAX's CPU default has none across processes).
Everything else asks `process_slot()` and `is_primary()`, which give (0, 1) and True in a
single process, so single-process runs are unchanged.
"""

from __future__ import annotations

import os

import jax
import numpy as np

from bmocap_jax.errors import ConfigError

COORDINATOR_ENV = "JAX_COORDINATOR_ADDRESS"
NUM_PROCESSES_ENV = "JAX_NUM_PROCESSES"
PROCESS_ID_ENV = "JAX_PROCESS_ID"


def cluster_detected() -> str | None:
    """The cluster launcher whose environment says this is one of several processes, if any."""
    if os.environ.get(COORDINATOR_ENV) and os.environ.get(NUM_PROCESSES_ENV):
        return "JAX environment variables"
    if os.environ.get("SLURM_JOB_ID") and int(os.environ.get("SLURM_NTASKS", "1")) > 1:
        return "Slurm"
    if int(os.environ.get("OMPI_COMM_WORLD_SIZE", "1")) > 1:
        return "Open MPI"
    return None


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    if value is None or value == "":
        return None
    try:
        return int(value)
    except ValueError as exc:
        raise ConfigError(f"environment variable {name} must be an integer, got {value!r}") from exc


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> tuple[int, int]:
    """Join the multi-process runtime (once per process; a second call is a no-op). Returns
    (process index, process count). Arguments left out come from the JAX_* variables above or
    from the cluster JAX detects."""
    if jax.distributed.is_initialized():
        return process_slot()
    coordinator = coordinator or os.environ.get(COORDINATOR_ENV)
    num_processes = num_processes if num_processes is not None else _env_int(NUM_PROCESSES_ENV)
    process_id = process_id if process_id is not None else _env_int(PROCESS_ID_ENV)
    if num_processes is not None and num_processes < 1:
        raise ConfigError(f"--num-processes must be at least 1, got {num_processes}")
    if process_id is not None and num_processes is not None and not 0 <= process_id < num_processes:
        raise ConfigError(
            f"--process-id must be in 0..{num_processes - 1} for {num_processes} processes, "
            f"got {process_id}"
        )
    if coordinator is None and cluster_detected() is None:
        raise ConfigError(
            "--distributed needs a coordinator: give --coordinator HOST:PORT --num-processes N "
            f"--process-id I (or set {COORDINATOR_ENV}, {NUM_PROCESSES_ENV}, {PROCESS_ID_ENV}), "
            "or launch under Slurm or Open MPI"
        )
    # gloo: CPU collectives across processes; a GPU or TPU backend brings its own
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
    )
    return process_slot()


def process_slot() -> tuple[int, int]:
    """(this process's index, the number of processes): (0, 1) without the runtime."""
    return jax.process_index(), jax.process_count()


def is_primary() -> bool:
    """Whether this process writes the logs, run records and progress bars (process 0)."""
    return jax.process_index() == 0


def local_batch_size(global_batch: int) -> int:
    """The rows of each global batch this process reads (its devices' share)."""
    index, count = process_slot()
    if global_batch % count:
        raise ConfigError(
            f"data.batch_size {global_batch} is not divisible by {count} processes"
        )
    return global_batch // count


def local_rows(batch: dict) -> dict:
    """This process's rows of a global batch every process computed whole (scalars whole):
    rows i*b .. (i+1)*b - 1 for process i of n; the batch itself in a single process."""
    index, count = process_slot()
    if count == 1:
        return batch

    def rows(x):
        if not np.ndim(x):
            return x
        size = local_batch_size(x.shape[0])
        return x[index * size : (index + 1) * size]

    return {k: rows(v) for k, v in batch.items()}


def barrier(name: str) -> None:
    """Wait until every process reaches the barrier `name` (nothing in a single process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
