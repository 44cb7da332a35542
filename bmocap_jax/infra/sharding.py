"""Device meshes and shardings for data-parallel jit (the modern form of pjit).

Meshes use Auto axis types: under the Explicit default a contraction over the sharded batch axis
(the codebook EMA's one_hot(idx).T @ z) raises a sharding type error even on one device.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"


def make_mesh(num_devices: int | None = None, axis: str = DATA_AXIS) -> Mesh:
    """1-D mesh over the first `num_devices` devices (all by default)."""
    devices = jax.devices()
    n = len(devices) if num_devices is None else num_devices
    if n > len(devices):
        raise ValueError(f"asked for {n} devices, only {len(devices)} available")
    return Mesh(np.array(devices[:n]), (axis,), axis_types=(AxisType.Auto,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharded(mesh: Mesh, axis: str = DATA_AXIS) -> NamedSharding:
    """Leading (batch) axis split over the mesh axis, the rest replicated."""
    return NamedSharding(mesh, PartitionSpec(axis))


def put_batch(batch, mesh: Mesh):
    """Place a host batch (pytree of arrays with a leading batch axis) across the mesh."""
    sharding = batch_sharded(mesh, mesh.axis_names[0])
    return jax.tree.map(lambda x: jax.device_put(x, sharding), batch)


def put_replicated(tree, mesh: Mesh):
    sharding = replicated(mesh)
    return jax.tree.map(lambda x: jax.device_put(x, sharding), tree)


def jit_train_step(step_fn, mesh: Mesh, replicated_args: int = 0):
    """`step_fn(state, batch, *extra)` jitted for data parallelism over `mesh`: state (donated)
    and the `replicated_args` extra arguments replicated, the batch split on its leading axis;
    the new state and the metrics come back replicated."""
    repl = replicated(mesh)
    return jax.jit(
        step_fn,
        in_shardings=(repl, batch_sharded(mesh, mesh.axis_names[0])) + (repl,) * replicated_args,
        out_shardings=(repl, repl),
        donate_argnums=0,
    )
