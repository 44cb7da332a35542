"""The generator's speed-motivated pieces compute what the plain forms compute: the dense matmul's
custom gradient against autodiff of x @ W, the residual stream's stored gradient against the
identity, and the 16-bit dropout's expectation."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax.generator import gpt


@pytest.mark.parametrize("n_in,n_out", [(8, 32), (32, 8), (16, 16)])  # both gradient forms
def test_matmul_gradient_equals_autodiff_of_x_at_w(n_in, n_out):
    kx, kw, kg = jax.random.split(jax.random.key(0), 3)
    x = jax.random.normal(kx, (40, n_in))
    w = jax.random.normal(kw, (n_in, n_out))
    g = jax.random.normal(kg, (40, n_out))

    def pullback(f):
        y, vjp = jax.vjp(f, x, w)
        return (y, *vjp(g))

    ours = jax.jit(lambda: pullback(gpt._matmul))()
    plain = jax.jit(lambda: pullback(lambda a, b: a @ b))()
    for a, b in zip(ours, plain):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)


def test_matmul_gradient_keeps_the_operand_dtypes_in_bfloat16():
    x = jnp.ones((6, 4), jnp.bfloat16)
    w = jnp.ones((4, 10), jnp.bfloat16)
    y, vjp = jax.vjp(gpt._matmul, x, w)
    dx, dw = vjp(jnp.ones((6, 10), jnp.bfloat16))
    assert y.dtype == dx.dtype == dw.dtype == jnp.bfloat16
    np.testing.assert_array_equal(np.asarray(dw, np.float32), np.full((4, 10), 6.0))


def test_dense_takes_the_custom_matmul_and_keeps_nn_dense_parameters():
    dense = gpt._dense(12, name="d")
    x = jax.random.normal(jax.random.key(1), (2, 5, 7))
    params = dense.init(jax.random.key(2), x)["params"]
    assert {k: v.shape for k, v in params.items()} == {"kernel": (7, 12), "bias": (12,)}
    ref = nn.Dense(12)
    loss = lambda m, p: jnp.sum(jnp.sin(m.apply({"params": p}, x)))  # noqa: E731
    g_ours = jax.grad(lambda p: loss(dense, p))(params)
    g_ref = jax.grad(lambda p: loss(ref, p))(params)
    for name in params:
        np.testing.assert_allclose(np.asarray(g_ours[name]), np.asarray(g_ref[name]),
                                   rtol=1e-5, atol=1e-6)


def test_stored_gradient_is_the_identity_for_finite_gradients():
    x = jax.random.normal(jax.random.key(3), (4, 9, 16))
    f = lambda h: jnp.sum(jnp.tanh(h) * jnp.arange(16.0))  # noqa: E731
    g_ours = jax.jit(jax.grad(lambda h: f(gpt.stored_gradient(h))))(x)
    g_plain = jax.jit(jax.grad(f))(x)
    np.testing.assert_array_equal(np.asarray(g_ours), np.asarray(g_plain))
    np.testing.assert_array_equal(np.asarray(gpt.stored_gradient(x)), np.asarray(x))


def test_stored_gradient_turns_an_infinite_gradient_into_nan_and_keeps_the_rest():
    x = jnp.array([1.0, 2.0, 3.0])
    scale = jnp.array([1.0, jnp.inf, 2.0])
    g = jax.grad(lambda h: jnp.sum(gpt.stored_gradient(h) * scale))(x)
    assert np.isnan(np.asarray(g)[1])
    np.testing.assert_array_equal(np.asarray(g)[[0, 2]], [1.0, 2.0])


def test_dropout_keeps_the_expectation_and_is_the_identity_when_deterministic():
    drop = gpt.Dropout(0.1)
    x = jnp.ones((32, 51, 256))
    out = drop.apply({}, x, deterministic=False, rngs={"dropout": jax.random.key(5)})
    kept = np.asarray(out) != 0
    keep_prob = 1 - round(0.1 * 65536) / 65536
    np.testing.assert_allclose(np.asarray(out)[kept], 1 / keep_prob, rtol=1e-6)
    assert abs(float(np.mean(np.asarray(out))) - 1.0) < 5 * np.sqrt(0.1 / 0.9 / x.size)
    np.testing.assert_array_equal(np.asarray(drop.apply({}, x, deterministic=True)), np.asarray(x))
    other = drop.apply({}, x, deterministic=False, rngs={"dropout": jax.random.key(6)})
    assert np.mean(kept != (np.asarray(other) != 0)) > 0.1
