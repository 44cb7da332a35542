"""The tokenizer's hand-written gradients and rewrites against autodiff of the plain forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax.configs import tokenizer as tc
from bmocap_jax.infra import loop
from bmocap_jax.tokenizer import encdec, steps


def _plain_conv(x, w, stride, padding, dilation):
    return jax.lax.conv_general_dilated(x, w, (stride,), [padding], rhs_dilation=(dilation,),
                                        dimension_numbers=("NWC", "WIO", "NWC"))


def _value_and_grads(conv, x, w, probe):
    """sum(conv(x, w) * probe) and its gradients in x and w."""
    return jax.jit(jax.value_and_grad(lambda x, w: jnp.sum(conv(x, w) * probe), (0, 1)))(x, w)


CASES = [  # (taps, stride, (left, right) padding, dilation, length, in, out)
    (3, 1, (1, 1), 1, 16, 8, 6),      # the residual blocks' and the stacks' k3 convolutions
    (3, 1, (9, 9), 9, 20, 8, 8),      # dilation 9 wider than half the clip
    (3, 1, (3, 3), 3, 7, 5, 8),       # dilation 3, odd length
    (4, 2, (1, 1), 1, 16, 8, 8),      # the encoder's stride-2 k4 downsampling
    (4, 2, (1, 1), 1, 10, 3, 5),
    (1, 1, (0, 0), 1, 12, 8, 4),      # the residual blocks' k1 convolutions
    (2, 1, (1, 0), 1, 9, 4, 6),       # the upsampling phases' one-sided padding
    (2, 1, (0, 1), 1, 9, 4, 6),
    (3, 2, (0, 0), 1, 11, 4, 4),      # stride 2 whose last input frames are never read
]


@pytest.mark.parametrize("taps,stride,padding,dilation,length,width_in,width_out", CASES)
def test_conv1d_gradients_equal_autodiff(taps, stride, padding, dilation, length, width_in,
                                         width_out):
    rng = np.random.default_rng(taps * 100 + length)
    x = jnp.asarray(rng.standard_normal((3, length, width_in)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((taps, width_in, width_out)), jnp.float32)
    out = _plain_conv(x, w, stride, padding, dilation)
    probe = jnp.asarray(rng.standard_normal(out.shape), jnp.float32)
    ours = _value_and_grads(lambda x, w: encdec.conv1d(x, w, stride, padding, dilation), x, w,
                            probe)
    ref = _value_and_grads(lambda x, w: _plain_conv(x, w, stride, padding, dilation), x, w,
                           probe)
    np.testing.assert_array_equal(np.asarray(ours[0]), np.asarray(ref[0]))  # the same forward
    for got, want in zip(ours[1], ref[1]):
        scale = float(jnp.max(jnp.abs(want)))
        assert scale > 0
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5 * scale, rtol=0)


def test_conv1d_gradients_in_bfloat16_keep_the_dtypes_and_values():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((2, 16, 8)), jnp.bfloat16)
    w = jnp.asarray(rng.standard_normal((3, 8, 8)), jnp.bfloat16)
    probe = jnp.asarray(rng.standard_normal((2, 16, 8)), jnp.bfloat16)
    _, (gx, gw) = _value_and_grads(lambda x, w: encdec.conv1d(x, w, 1, (1, 1), 1), x, w, probe)
    _, (rx, rw) = _value_and_grads(lambda x, w: _plain_conv(x, w, 1, (1, 1), 1), x, w, probe)
    assert gx.dtype == gw.dtype == jnp.bfloat16
    for got, want in ((gx, rx), (gw, rw)):
        want = np.asarray(want, np.float32)
        np.testing.assert_allclose(np.asarray(got, np.float32), want,
                                   atol=0.02 * np.abs(want).max(), rtol=0)


@pytest.mark.parametrize("factor", [2, 3, 4])
def test_upsampled_conv_equals_nearest_upsampling_then_the_conv(factor):
    """Same parameters (names, shapes, initial values) as Conv1d; same outputs and gradients as
    jnp.repeat followed by the k3 padding-1 convolution."""
    rng = np.random.default_rng(factor)
    x = jnp.asarray(rng.standard_normal((2, 7, 8)), jnp.float32)
    ours = encdec.UpsampledConv1d(6, factor=factor)
    plain = encdec.Conv1d(6, 3, padding=1)
    variables = ours.init(jax.random.key(0), x)
    np.testing.assert_array_equal(
        variables["params"]["kernel"],
        plain.init(jax.random.key(0), jnp.repeat(x, factor, axis=1))["params"]["kernel"])
    probe = jnp.asarray(rng.standard_normal((2, 7 * factor, 6)), jnp.float32)

    def loss(module, up):
        return lambda v, x: jnp.sum(module.apply(v, jnp.repeat(x, factor, 1) if up else x) * probe)

    got = jax.value_and_grad(loss(ours, False), (0, 1))(variables, x)
    want = jax.value_and_grad(loss(plain, True), (0, 1))(variables, x)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-5)
    for g, w in zip(jax.tree.leaves(got[1]), jax.tree.leaves(want[1])):
        scale = float(jnp.abs(w).max())
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), atol=1e-5 * scale)


def test_upsampled_conv_rejects_other_convolutions():
    x = jnp.zeros((1, 4, 3))
    with pytest.raises(ValueError, match="k3, padding 1"):
        encdec.UpsampledConv1d(4, kernel_size=5, padding=2).init(jax.random.key(0), x)


def test_phase_kernels_sum_the_taps_landing_on_each_input():
    w = jnp.arange(3.0)[:, None, None] * jnp.ones((3, 1, 1)) + 1.0  # taps 1, 2, 3
    (lo0, k0), (lo1, k1) = encdec.phase_kernels(w, 2)
    assert (lo0, lo1) == (-1, 0)
    assert k0[:, 0, 0].tolist() == [1.0, 5.0] and k1[:, 0, 0].tolist() == [3.0, 3.0]
    phases = encdec.phase_kernels(w, 3)
    assert [(lo, k[:, 0, 0].tolist()) for lo, k in phases] == [
        (-1, [1.0, 5.0]), (0, [6.0]), (0, [3.0, 3.0])]


@pytest.mark.parametrize("token", [1.5, np.inf, -np.inf, np.nan])
def test_after_returns_x_bit_for_bit_whatever_the_token(token):
    """(Subnormals aside: XLA:CPU flushes them to zero in any arithmetic, the convolutions'
    included.)"""
    x = jnp.asarray([0.0, -0.0, 1e-30, -3.5, np.inf, -np.inf, 2.0**100], jnp.float32)
    got = jax.jit(encdec.after)(x, jnp.full((2, 3), token, jnp.float32))
    np.testing.assert_array_equal(np.asarray(got).view(np.uint32), np.asarray(x).view(np.uint32))


@pytest.mark.parametrize("kept", [True, False])
def test_init_state_compiled_ahead_equals_the_traced_program(kept, monkeypatch):
    """The AOT path (outside a trace), program kept or dropped after use, gives the same bits as
    the jitted program, and jax.eval_shape still traces it."""
    if not kept:
        monkeypatch.setattr(loop, "KEEP_PROGRAM_MAX_BYTES", 0)
    cfg = tc.get_config("cpu_small")
    model = steps.build_model(cfg.model, cfg.quantizer)
    tx = steps.make_optimizer(cfg.optim, 10)
    loop._kept_program.cache_clear()
    state = steps.init_state(model, tx, 3, cfg.data.window)
    assert loop._kept_program.cache_info().currsize == int(kept)
    traced = steps._fresh_state(steps.rng.stream_key(3, "params"), model, tx, cfg.data.window)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(traced)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    shapes = jax.eval_shape(lambda: steps.init_state(model, tx, 3, cfg.data.window))
    assert jax.tree.map(lambda s: s.shape, shapes) == jax.tree.map(jnp.shape, state)
    other = steps.init_state(model, tx, 4, cfg.data.window)
    assert not np.array_equal(np.asarray(jax.tree.leaves(other.params)[0]),
                              np.asarray(jax.tree.leaves(state.params)[0]))
