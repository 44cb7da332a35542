"""Direct tests of bmocap_jax.infra.checkpointing: orbax round trips, step bookkeeping, errors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from bmocap_jax.errors import DataError
from bmocap_jax.infra import sharding
from bmocap_jax.infra.checkpointing import Checkpointer, abstract_like
from bmocap_jax.infra.state import TrainState


def small_state(offset: float = 0.0) -> TrainState:
    params = {
        "dense": {
            "kernel": jnp.asarray(np.random.default_rng(0).standard_normal((3, 4)), jnp.float32)
            + offset,
            "bias": jnp.arange(4, dtype=jnp.float32) / 3.0 + offset,
        }
    }
    tx = optax.adam(1e-3)
    state = TrainState.create(
        params, tx, collections={"vq": {"count": jnp.arange(5, dtype=jnp.int32)}}
    )
    grads = jax.tree.map(lambda x: jnp.full_like(x, 0.1), params)
    return state.apply_gradients(grads, tx)


def assert_trees_identical(a, b):
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()


DATA = {"epoch": 2, "position": 17, "order": [3, 1, 2]}
CONFIG = {"model": {"width": 8, "name": "tiny"}, "lr": 0.001, "flags": [True, False]}


def test_round_trip_is_bit_identical(tmp_path):
    state = small_state()
    with Checkpointer(tmp_path / "ckpt") as ckpt:
        ckpt.save(3, state, DATA, CONFIG)
    with Checkpointer(tmp_path / "ckpt") as ckpt:  # a fresh manager, as a resumed run has
        assert ckpt.latest_step() == 3
        restored, data_state, config = ckpt.restore(abstract_like(state))
    assert isinstance(restored, TrainState)
    assert int(restored.step) == 1
    assert_trees_identical(restored, state)
    assert data_state == DATA
    assert config == CONFIG


def test_restore_a_given_step_and_defaults(tmp_path):
    with Checkpointer(tmp_path, max_to_keep=None) as ckpt:
        ckpt.save(1, small_state(0.0), {"position": 1})
        ckpt.save(2, small_state(10.0))  # no data / config: saved as {}
        first, data1, _ = ckpt.restore(abstract_like(small_state()), step=1)
        latest, data2, config2 = ckpt.restore(abstract_like(small_state()))
    assert_trees_identical(first, small_state(0.0))
    assert_trees_identical(latest, small_state(10.0))
    assert data1 == {"position": 1}
    assert data2 == {} and config2 == {}


def test_steps_and_max_to_keep_pruning(tmp_path):
    state = small_state()
    with Checkpointer(tmp_path, max_to_keep=2) as ckpt:
        assert ckpt.latest_step() is None and ckpt.all_steps() == []
        for step in (5, 10, 15):
            ckpt.save(step, state)
        assert ckpt.latest_step() == 15
        assert sorted(ckpt.all_steps()) == [10, 15]
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.isdigit()) == ["10", "15"]
    with Checkpointer(tmp_path, max_to_keep=2) as ckpt:
        assert sorted(ckpt.all_steps()) == [10, 15]


def test_max_to_keep_none_keeps_everything(tmp_path):
    with Checkpointer(tmp_path, max_to_keep=None) as ckpt:
        for step in (1, 2, 3, 4):
            ckpt.save(step, {"x": jnp.float32(step)})
        assert sorted(ckpt.all_steps()) == [1, 2, 3, 4]


def test_read_config_without_state(tmp_path):
    with Checkpointer(tmp_path, max_to_keep=None) as ckpt:
        ckpt.save(1, small_state(), config={"version": 1})
        ckpt.save(2, small_state(), config={"version": 2})
    with Checkpointer(tmp_path, max_to_keep=None) as ckpt:
        assert ckpt.read_config() == {"version": 2}
        assert ckpt.read_config(step=1) == {"version": 1}


@pytest.mark.parametrize("method", ["restore", "read_config"])
def test_empty_folder_raises_data_error_naming_it(tmp_path, method):
    folder = tmp_path / "no_runs_here"
    with Checkpointer(folder) as ckpt:
        args = (abstract_like(small_state()),) if method == "restore" else ()
        with pytest.raises(DataError, match="no_runs_here"):
            getattr(ckpt, method)(*args)


def test_abstract_like_shapes_dtypes_and_sharding():
    mesh = sharding.make_mesh(1)
    target = sharding.replicated(mesh)
    tree = {
        "a": jnp.zeros((2, 3), jnp.float32),
        "b": [jnp.ones(4, jnp.int32), jax.ShapeDtypeStruct((5,), jnp.bfloat16)],
    }
    out = abstract_like(tree, target)
    leaves = jax.tree.leaves(out)
    assert all(isinstance(x, jax.ShapeDtypeStruct) for x in leaves)
    assert jax.tree.structure(out) == jax.tree.structure(tree)
    assert [(x.shape, x.dtype) for x in leaves] == [
        ((2, 3), jnp.float32),
        ((4,), jnp.int32),
        ((5,), jnp.bfloat16),
    ]
    assert all(x.sharding == target for x in leaves)


def test_abstract_like_keeps_array_sharding_when_none_given():
    mesh = sharding.make_mesh(1)
    placed = sharding.put_batch({"x": np.zeros((4, 2), np.float32)}, mesh)
    out = abstract_like(placed)
    assert out["x"].sharding == sharding.batch_sharded(mesh)
    assert out["x"].shape == (4, 2)


def test_restore_onto_sharded_target(tmp_path):
    mesh = sharding.make_mesh(1)
    state = small_state()
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(1, state)
        restored, _, _ = ckpt.restore(abstract_like(state, sharding.replicated(mesh)))
    assert_trees_identical(restored, state)
    assert all(x.sharding == sharding.replicated(mesh) for x in jax.tree.leaves(restored))
