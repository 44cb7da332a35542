"""Direct tests of bmocap_jax.infra.state: TrainState and count_params, against closed forms."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from bmocap_jax.infra.state import TrainState, count_params


def test_create_starts_at_step_zero_with_optimizer_state():
    tx = optax.sgd(0.1)
    state = TrainState.create({"w": jnp.float32(1.0)}, tx)
    assert state.step.dtype == jnp.int32 and state.step.shape == () and int(state.step) == 0
    assert state.collections == {}
    assert jax.tree.structure(state.opt_state) == jax.tree.structure(
        tx.init({"w": jnp.float32(1.0)})
    )


def test_sgd_step_closed_form():
    tx = optax.sgd(0.1)
    state = TrainState.create({"w": jnp.float32(1.0)}, tx)
    state = state.apply_gradients({"w": jnp.float32(2.0)}, tx)
    np.testing.assert_allclose(float(state.params["w"]), 0.8, rtol=1e-6)
    assert int(state.step) == 1
    state = state.apply_gradients({"w": jnp.float32(-1.0)}, tx)
    np.testing.assert_allclose(float(state.params["w"]), 0.9, rtol=1e-6)
    assert int(state.step) == 2


def test_momentum_state_is_carried():
    # sgd with momentum 0.5: trace_1 = g1, trace_2 = g2 + 0.5 * g1; w -= 0.1 * trace
    tx = optax.sgd(0.1, momentum=0.5)
    state = TrainState.create({"w": jnp.float32(1.0)}, tx)
    state = state.apply_gradients({"w": jnp.float32(2.0)}, tx)
    state = state.apply_gradients({"w": jnp.float32(2.0)}, tx)
    np.testing.assert_allclose(float(state.params["w"]), 1.0 - 0.1 * 2.0 - 0.1 * 3.0, rtol=1e-6)


def test_collections_replaced_only_when_passed():
    tx = optax.sgd(0.1)
    codebook = {"codebook": {"embed": jnp.arange(3.0)}}
    state = TrainState.create({"w": jnp.float32(1.0)}, tx, collections=codebook)
    kept = state.apply_gradients({"w": jnp.float32(0.0)}, tx)
    np.testing.assert_array_equal(kept.collections["codebook"]["embed"], [0.0, 1.0, 2.0])
    new = {"codebook": {"embed": jnp.array([5.0, 6.0, 7.0])}}
    replaced = state.apply_gradients({"w": jnp.float32(0.0)}, tx, collections=new)
    np.testing.assert_array_equal(replaced.collections["codebook"]["embed"], [5.0, 6.0, 7.0])
    # the original is untouched (immutable dataclass)
    np.testing.assert_array_equal(state.collections["codebook"]["embed"], [0.0, 1.0, 2.0])


def test_variables_merges_params_and_collections():
    tx = optax.sgd(0.1)
    params = {"dense": {"kernel": jnp.ones((2, 3))}}
    state = TrainState.create(params, tx, collections={"batch_stats": {"mean": jnp.zeros(3)}})
    variables = state.variables()
    assert set(variables) == {"params", "batch_stats"}
    assert variables["params"] is params
    assert TrainState.create(params, tx).variables() == {"params": params}


def test_apply_gradients_under_jit_matches_eager():
    tx = optax.adam(1e-2)
    params = {"a": jnp.array([1.0, -2.0]), "b": jnp.float32(3.0)}
    grads = {"a": jnp.array([0.5, 0.25]), "b": jnp.float32(-1.0)}
    state = TrainState.create(params, tx)
    step = jax.jit(lambda s, g: s.apply_gradients(g, tx))
    jitted, eager = step(state, grads), state.apply_gradients(grads, tx)
    assert int(jitted.step) == 1
    for x, y in zip(jax.tree.leaves(jitted), jax.tree.leaves(eager), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6)
    # adam's first step moves each parameter by lr * sign(grad)
    np.testing.assert_allclose(np.asarray(jitted.params["a"]), [1.0 - 1e-2, -2.0 - 1e-2], rtol=1e-5)
    np.testing.assert_allclose(float(jitted.params["b"]), 3.0 + 1e-2, rtol=1e-5)


def test_count_params():
    params = {"dense": {"kernel": jnp.ones((3, 4)), "bias": jnp.ones(4)}, "scale": jnp.float32(1.0)}
    assert count_params(params) == 12 + 4 + 1
    assert count_params({}) == 0
    assert isinstance(count_params(params), int)
