"""Direct tests of bmocap_jax.infra.sharding on the test process's single CPU device."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from jax.sharding import AxisType, NamedSharding, PartitionSpec

from bmocap_jax.infra import sharding


def test_make_mesh_over_all_devices_by_default():
    mesh = sharding.make_mesh()
    assert mesh.size == jax.device_count()
    assert mesh.axis_names == (sharding.DATA_AXIS,)
    assert list(mesh.devices.flat) == jax.devices()
    assert mesh.axis_types == (AxisType.Auto,)


def test_make_mesh_one_device_and_custom_axis():
    mesh = sharding.make_mesh(1, axis="batch")
    assert mesh.size == 1 and mesh.devices.shape == (1,)
    assert mesh.axis_names == ("batch",)
    assert mesh.devices.flat[0] == jax.devices()[0]


def test_make_mesh_more_devices_than_exist():
    n = jax.device_count() + 1
    with pytest.raises(ValueError, match=rf"asked for {n} devices, only {n - 1} available"):
        sharding.make_mesh(n)


def test_sharding_specs():
    mesh = sharding.make_mesh(1)
    rep = sharding.replicated(mesh)
    bat = sharding.batch_sharded(mesh)
    assert isinstance(rep, NamedSharding) and isinstance(bat, NamedSharding)
    assert rep.mesh is mesh and bat.mesh is mesh
    assert rep.spec == PartitionSpec()
    assert bat.spec == PartitionSpec(sharding.DATA_AXIS)
    other = sharding.make_mesh(1, axis="other")
    assert sharding.batch_sharded(other, axis="other").spec == PartitionSpec("other")


def test_put_batch_keeps_values_and_places_on_mesh():
    mesh = sharding.make_mesh(1)
    host = {
        "x": np.arange(24, dtype=np.float32).reshape(4, 3, 2),
        "mask": np.array([True, False, True, True]),
        "ids": np.array([7, 8, 9, 10], dtype=np.int32),
    }
    placed = sharding.put_batch(host, mesh)
    assert set(placed) == set(host)
    for name, value in host.items():
        out = placed[name]
        assert isinstance(out, jax.Array)
        assert out.sharding == sharding.batch_sharded(mesh)
        assert out.dtype == value.dtype and out.shape == value.shape
        np.testing.assert_array_equal(np.asarray(out), value)


def test_put_replicated_keeps_values():
    mesh = sharding.make_mesh(1)
    tree = {"w": np.linspace(0, 1, 5, dtype=np.float32), "s": np.int32(3)}
    placed = sharding.put_replicated(tree, mesh)
    assert placed["w"].sharding == sharding.replicated(mesh)
    np.testing.assert_array_equal(np.asarray(placed["w"]), tree["w"])
    assert int(placed["s"]) == 3


def test_jit_over_batch_sharded_input_contracting_batch_axis():
    # the module docstring's case: a contraction over the sharded batch axis must compile
    mesh = sharding.make_mesh(1)
    batch = sharding.put_batch(
        {"z": np.ones((6, 3), np.float32), "idx": np.array([0, 1, 1, 2, 2, 2])}, mesh
    )
    f = jax.jit(lambda b: jax.nn.one_hot(b["idx"], 3).T @ b["z"])
    np.testing.assert_allclose(np.asarray(f(batch)), np.array([[1.0] * 3, [2.0] * 3, [3.0] * 3]))
