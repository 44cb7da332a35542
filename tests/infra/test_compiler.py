"""infra.compiler's train-step options reach XLA and remove the defensive copies of an in-place,
donated optimiser update (optax's AdamW, as the train steps use it), values unchanged."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from bmocap_jax.infra import sharding
from bmocap_jax.infra.compiler import TRAIN_STEP_OPTIONS

TX = optax.adamw(1e-3, b1=0.5, b2=0.9, weight_decay=1e-6)


def _update(params, opt_state, grads):
    updates, opt_state = TX.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def _copies(jitted, *args) -> int:
    return jitted.lower(*args).compile().as_text().count(" copy(")


def _tree():
    keys = jax.random.split(jax.random.key(0), 3)
    p = {"a": jax.random.normal(keys[0], (64, 256)), "b": jax.random.normal(keys[1], (256,)),
         "c": jax.random.normal(keys[2], (32, 32))}
    return p, TX.init(p), jax.tree.map(lambda x: 0.1 * x + 0.01, p)


def test_train_step_options_remove_copies_and_keep_the_values():
    p, o, g = _tree()
    plain = jax.jit(_update, donate_argnums=(0, 1))
    tuned = jax.jit(_update, donate_argnums=(0, 1), compiler_options=TRAIN_STEP_OPTIONS)
    assert _copies(tuned, p, o, g) < _copies(plain, p, o, g)
    copy = lambda t: jax.tree.map(jnp.copy, t)  # noqa: E731  (donation consumes the inputs)
    a = plain(copy(p), copy(o), g)
    b = tuned(copy(p), copy(o), g)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_the_sharded_train_step_is_compiled_with_them():
    p, o, g = _tree()

    def step(state, batch):
        grads = jax.tree.map(lambda x: x * jnp.mean(batch), g)
        return _update(*state, grads), {}

    state, batch = (p, o), jnp.ones((4, 8))
    ours = sharding.jit_train_step(step, sharding.make_mesh(1))
    plain = jax.jit(step, donate_argnums=0)
    assert _copies(ours, state, batch) < _copies(plain, state, batch)
