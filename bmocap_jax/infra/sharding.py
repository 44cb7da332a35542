"""Device meshes and shardings for data-parallel jit (the modern form of pjit).

Meshes use Auto axis types: under the Explicit default a contraction over the sharded batch axis
(the codebook EMA's one_hot(idx).T @ z) raises a sharding type error even on one device.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

from bmocap_jax.errors import ConfigError
from bmocap_jax.infra.compiler import TRAIN_STEP_OPTIONS

DATA_AXIS = "data"


def make_mesh(num_devices: int | None = None, axis: str = DATA_AXIS) -> Mesh:
    """1-D mesh over the first `num_devices` devices (all by default).

    With several processes, all devices means every process's (the global mesh training uses);
    fewer than all means this process's own first devices (a process-local mesh, for
    inference and restores), since another process's devices cannot hold this one's arrays.
    """
    devices = jax.devices()
    n = len(devices) if num_devices is None else num_devices
    if n > len(devices):
        raise ValueError(f"asked for {n} devices, only {len(devices)} available")
    if jax.process_count() > 1 and n < len(devices):
        local = jax.local_devices()
        if n > len(local):
            raise ValueError(
                f"asked for {n} devices: with {jax.process_count()} processes a mesh spans all "
                f"{len(devices)} devices or at most this process's {len(local)}"
            )
        devices = local
    return Mesh(np.array(devices[:n]), (axis,), axis_types=(AxisType.Auto,))


def training_mesh(devices: int | None, *batch_sizes: int) -> Mesh:
    """The data-parallel mesh of a training run over `devices` (run.devices; 0 or None: all)
    devices, each of `batch_sizes` divisible by their count; with several processes it must be
    all of them (every process takes part)."""
    n = devices or jax.device_count()
    if jax.process_count() > 1 and n != jax.device_count():
        raise ConfigError(
            f"run.devices {n}: a run over {jax.process_count()} processes trains on all "
            f"{jax.device_count()} devices (leave run.devices at 0)"
        )
    for batch_size in batch_sizes:
        if batch_size % n:
            raise ConfigError(f"data.batch_size {batch_size} is not divisible by {n} devices")
    return make_mesh(n)


def is_global(mesh: Mesh) -> bool:
    """Whether the mesh reaches devices of other processes (its batches are then assembled
    from each process's own rows)."""
    return mesh.devices.size > len(mesh.local_devices)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharded(mesh: Mesh, axis: str = DATA_AXIS) -> NamedSharding:
    """Leading (batch) axis split over the mesh axis, the rest replicated."""
    return NamedSharding(mesh, PartitionSpec(axis))


def put_batch(batch, mesh: Mesh):
    """Place a host batch (pytree of arrays with a leading batch axis; scalars are replicated)
    across the mesh. On a mesh over several processes each process passes its own rows (see
    `infra.distributed.local_batch_size`) and gets the global batch back."""
    split, repl = batch_sharded(mesh, mesh.axis_names[0]), replicated(mesh)
    assemble = is_global(mesh)

    def place(x):
        target = split if np.ndim(x) else repl
        if assemble:
            return jax.make_array_from_process_local_data(target, np.asarray(x))
        return jax.device_put(x, target)

    return jax.tree.map(place, batch)


def put_replicated(tree, mesh: Mesh):
    """Every leaf (the same on every process) replicated over `mesh`; host arrays become jax
    arrays first, which a mesh over several processes requires."""
    sharding = replicated(mesh)
    return jax.tree.map(lambda x: jax.device_put(jnp.asarray(x), sharding), tree)


def jit_train_step(step_fn, mesh: Mesh, replicated_args: int = 0):
    """`step_fn(state, batch, *extra)` jitted for data parallelism over `mesh`: state (donated)
    and the `replicated_args` extra arguments replicated, the batch split on its leading axis;
    the new state and the metrics come back replicated. Compiled with
    `compiler.TRAIN_STEP_OPTIONS` (in-place updates without defensive copies)."""
    repl = replicated(mesh)
    return jax.jit(
        step_fn,
        in_shardings=(repl, batch_sharded(mesh, mesh.axis_names[0])) + (repl,) * replicated_args,
        out_shardings=(repl, repl),
        donate_argnums=0,
        compiler_options=TRAIN_STEP_OPTIONS,
    )
