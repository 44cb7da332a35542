"""T2M-GPT's 1-D convolutional encoder and decoder, in (batch, time, channels) layout.

Module and parameter names follow the PyTorch state dict (`model_0`, `model_2`, ...) so that
converted weights map one to one (see `bmocap_jax.interop.t2mgpt`). Both residual stacks run
their dilations in reverse order (9, 3, 1 for depth 3, growth 3), encoder included.

Precision: `dtype` is the compute dtype of every convolution (inputs, kernels and biases are
cast to it; the parameters themselves are float32); None computes in the input's dtype.

Masks: every convolution input is multiplied by the validity mask of its time resolution, so a
padded clip gives, at its valid positions, exactly what the clip alone gives (the convolutions'
zero padding at the clip's end is reproduced by the zeros of the mask).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

Array = jax.Array

ACTIVATIONS: dict[str, Callable[[Array], Array]] = {
    "relu": nn.relu,
    "silu": nn.silu,
    "gelu": lambda x: nn.gelu(x, approximate=False),  # torch nn.GELU() is the exact erf form
}


def _masked(x: Array, mask: Array | None) -> Array:
    return x if mask is None else x * mask[..., None].astype(x.dtype)


def _conv(x: Array, kernel: Array, stride: int, padding: tuple[int, int],
          dilation: int) -> Array:
    return jax.lax.conv_general_dilated(
        x, kernel, window_strides=(stride,), padding=[padding],
        rhs_dilation=(dilation,), dimension_numbers=("NWC", "WIO", "NWC"))


def after(x: Array, token: Array) -> Array:
    """x, bit for bit, but computed only once `token` exists (x times a runtime 1.0 made from
    it). In a backward pass this keeps XLA:CPU from scheduling x's uses (the transposed copy of
    a saved activation that the kernel gradient needs) as soon as x exists, in the forward
    pass, from where they would stay alive through the whole backward (at paper widths, 45 MB of
    the step's temporary memory). lax.optimization_barrier does not order XLA:CPU's schedule."""
    one = 1 + 0 * jnp.isfinite(token.reshape(-1)[0]).astype(x.dtype)  # 0 x (0 or 1): exactly 0
    return x * one


@partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def conv1d(x: Array, kernel: Array, stride: int, padding: tuple[int, int],
           dilation: int) -> Array:
    """(B, T, in) x (k, in, out) -> (B, T', out), zero-padded by (left, right) frames.

    The kernel's gradient is autodiff's. The input's is one matmul, dy @ kernel^T as a
    (B T', k in) block of per-tap columns, whose columns are then added back at the input
    positions they came from (`_columns_to_input`). Autodiff's form is a convolution of dy
    with the tap-reversed, in/out-swapped kernel, which XLA:CPU builds by a slow strided copy,
    and, for a strided convolution, runs over dy dilated with zeros (twice the work).
    """
    return _conv(x, kernel, stride, padding, dilation)


def _conv_fwd(x, kernel, stride, padding, dilation):
    return _conv(x, kernel, stride, padding, dilation), (x, kernel)


def _conv_bwd(stride, padding, dilation, saved, dy):
    x, kernel = saved
    x = after(x, dy)
    batch, t_out, out = dy.shape
    taps, width, _ = kernel.shape
    columns = jnp.dot(dy.reshape(batch * t_out, out), kernel.reshape(taps * width, out).T,
                      preferred_element_type=jnp.float32)  # the taps' sum in float32, as a conv
    dx = _columns_to_input(columns.reshape(batch, t_out, taps, width), x.shape[1],
                           stride, padding, dilation)
    _, kernel_vjp = jax.vjp(lambda w: _conv(x, w, stride, padding, dilation), kernel)
    return dx.astype(x.dtype), kernel_vjp(dy)[0]


def _columns_to_input(columns: Array, length: int, stride: int, padding: tuple[int, int],
                      dilation: int) -> Array:
    """Tap j of output t came from padded input position stride t + dilation j: add it back."""
    batch, t_out, taps, width = columns.shape
    span = stride * (t_out - 1) + 1
    size = max(dilation * (taps - 1) + span, length + sum(padding))
    zero = jnp.zeros((), columns.dtype)
    padded = sum(  # one fused sum of zero-padded (interior: the stride) columns
        jax.lax.pad(columns[:, :, j], zero,
                    [(0, 0, 0), (dilation * j, size - dilation * j - span, stride - 1), (0, 0, 0)])
        for j in range(taps))
    return padded[:, padding[0]:padding[0] + length]


conv1d.defvjp(_conv_fwd, _conv_bwd)


class Conv1d(nn.Module):
    """torch.nn.Conv1d semantics on (B, T, C): symmetric zero padding, stride, dilation.

    The kernel is (k, in, out) like flax.linen.Conv (torch's (out, in, k) transposed), and the
    initialisation is torch's default (uniform with bound 1 / sqrt(fan_in)). Parameters are
    float32; the convolution runs in `dtype` (None: the input's dtype).
    """

    features: int
    kernel_size: int
    stride: int = 1
    padding: int = 0
    dilation: int = 1
    dtype: Any = None

    @nn.compact
    def __call__(self, x: Array) -> Array:
        x, kernel, bias = self._params(x)
        padding = (self.padding, self.padding)
        return conv1d(x, kernel.astype(x.dtype), self.stride, padding, self.dilation) + bias

    def _params(self, x: Array) -> tuple[Array, Array, Array]:
        """x in the compute dtype, the float32 (k, in, out) kernel, the bias in x's dtype."""
        if self.dtype is not None:
            x = x.astype(self.dtype)
        in_features = x.shape[-1]
        fan_in = in_features * self.kernel_size
        bound = 1.0 / float(fan_in) ** 0.5
        uniform = lambda key, shape: jax.random.uniform(key, shape, jnp.float32, -bound, bound)  # noqa: E731
        kernel = self.param("kernel", uniform, (self.kernel_size, in_features, self.features))
        bias = self.param("bias", uniform, (self.features,))
        return x, kernel, bias.astype(x.dtype)


class UpsampledConv1d(Conv1d):
    """Nearest-neighbour upsampling by `factor`, then a k3 padding-1 Conv1d (same parameters).

    Computed at the input's resolution: output phase r of each input step sees inputs i-1, i,
    i+1 through the taps that land on them, so the taps landing on the same input are summed
    first (`phase_kernels`). For factor 2 that is two k2 convolutions instead of one k3 at twice
    the length: 2/3 of the work, and no upsampled copy.
    """

    factor: int = 2
    kernel_size: int = 3
    padding: int = 1

    @nn.compact
    def __call__(self, x: Array) -> Array:
        if (self.kernel_size, self.padding, self.stride, self.dilation) != (3, 1, 1, 1):
            raise ValueError("UpsampledConv1d is the k3, padding 1, stride 1 convolution only")
        x, kernel, bias = self._params(x)
        batch, length, _ = x.shape
        phases = []
        for lo, taps in phase_kernels(kernel, self.factor):  # taps summed in float32
            hi = lo + taps.shape[0] - 1  # offsets lo..hi of x: pad -lo before, hi after
            phases.append(conv1d(x, taps.astype(x.dtype), 1, (-lo, hi), 1))
        y = jnp.stack(phases, axis=2).reshape(batch, length * self.factor, -1)
        return y + bias


def phase_kernels(kernel: Array, factor: int) -> list[tuple[int, Array]]:
    """For each output phase r of a k3 padding-1 convolution after nearest upsampling by
    `factor`: (the first input offset lo, the kernel over offsets lo..hi). Tap j of phase r reads
    input offset floor((r + j - 1) / factor)."""
    plan = _phase_plan(factor)
    return [(lo, taps) for (lo, _), taps in zip(plan, _summed_taps(kernel, plan))]


def _phase_plan(factor: int) -> tuple[tuple[int, tuple[tuple[int, ...], ...]], ...]:
    """Per phase: (lo, for each offset lo..hi the taps j that land on it)."""
    plan = []
    for r in range(factor):
        offsets = [(r + j - 1) // factor for j in range(3)]
        groups = tuple(tuple(j for j in range(3) if offsets[j] == o)
                       for o in range(offsets[0], offsets[-1] + 1))
        plan.append((offsets[0], groups))
    return tuple(plan)


@partial(jax.custom_vjp, nondiff_argnums=(1,))
def _summed_taps(kernel: Array, plan) -> tuple[Array, ...]:
    return tuple(jnp.stack([sum(kernel[j] for j in group) for group in groups])
                 for _, groups in plan)


def _summed_taps_fwd(kernel, plan):
    return _summed_taps(kernel, plan), None


def _summed_taps_bwd(plan, _, grads):
    """Tap j's gradient is the sum of the phase taps it went into, built in one pass (autodiff
    pads each phase's share to the kernel's size and keeps them all until the sum)."""
    parts = [[] for _ in range(3)]
    for (_, groups), grad in zip(plan, grads):
        for g, group in enumerate(groups):
            for j in group:
                parts[j].append(grad[g])
    return (jnp.stack([sum(p) for p in parts]),)


_summed_taps.defvjp(_summed_taps_fwd, _summed_taps_bwd)


class ResConv1DBlock(nn.Module):
    """Pre-activation residual block: act -> conv k3 (dilated) -> act -> conv k1 -> + input."""

    width: int
    dilation: int
    activation: str = "relu"
    dtype: Any = None

    @nn.compact
    def __call__(self, x: Array, mask: Array | None = None) -> Array:
        act = ACTIVATIONS[self.activation]
        h = Conv1d(self.width, 3, padding=self.dilation, dilation=self.dilation,
                   dtype=self.dtype, name="conv1")(_masked(act(x), mask))
        h = Conv1d(self.width, 1, dtype=self.dtype, name="conv2")(act(h))
        return x + h


class Resnet1D(nn.Module):
    """`depth` residual blocks with dilations growth**i, in reverse order (largest first)."""

    width: int
    depth: int = 3
    growth: int = 3
    activation: str = "relu"
    dtype: Any = None

    @nn.compact
    def __call__(self, x: Array, mask: Array | None = None) -> Array:
        dilations = [self.growth**i for i in range(self.depth)][::-1]
        for i, d in enumerate(dilations):
            x = ResConv1DBlock(self.width, d, self.activation, self.dtype, name=f"model_{i}")(
                x, mask
            )
        return x


def downsample_mask(mask: Array | None, factor: int) -> Array | None:
    """Validity at a coarser time resolution (lengths are multiples of the factor)."""
    return None if mask is None else mask[:, ::factor]


def upsample_mask(mask: Array | None, factor: int) -> Array | None:
    return None if mask is None else jnp.repeat(mask, factor, axis=1)


class Encoder(nn.Module):
    """(B, T, D_in) -> (B, T / stride**down_t, code_dim)."""

    width: int = 512
    code_dim: int = 512
    down_t: int = 2
    stride_t: int = 2
    depth: int = 3
    growth: int = 3
    activation: str = "relu"
    dtype: Any = None

    @nn.compact
    def __call__(self, x: Array, mask: Array | None = None) -> Array:
        filter_t, pad_t = self.stride_t * 2, self.stride_t // 2
        conv = partial(Conv1d, dtype=self.dtype)
        x = nn.relu(conv(self.width, 3, padding=1, name="model_0")(_masked(x, mask)))
        for i in range(self.down_t):
            x = conv(
                self.width, filter_t, stride=self.stride_t, padding=pad_t, name=f"model_{2 + i}_0"
            )(_masked(x, mask))
            mask = downsample_mask(mask, self.stride_t)
            x = Resnet1D(
                self.width, self.depth, self.growth, self.activation, self.dtype,
                name=f"model_{2 + i}_1",
            )(x, mask)
        return conv(self.code_dim, 3, padding=1, name=f"model_{2 + self.down_t}")(
            _masked(x, mask)
        )


class Decoder(nn.Module):
    """(B, T', code_dim) -> (B, T' * stride**down_t, D_out)."""

    output_dim: int = 263
    width: int = 512
    down_t: int = 2
    stride_t: int = 2
    depth: int = 3
    growth: int = 3
    activation: str = "relu"
    dtype: Any = None

    @nn.compact
    def __call__(self, z: Array, mask: Array | None = None) -> Array:
        conv = partial(Conv1d, dtype=self.dtype)
        x = nn.relu(conv(self.width, 3, padding=1, name="model_0")(_masked(z, mask)))
        for i in range(self.down_t):
            x = Resnet1D(
                self.width, self.depth, self.growth, self.activation, self.dtype,
                name=f"model_{2 + i}_0",
            )(x, mask)
            x = UpsampledConv1d(self.width, factor=self.stride_t, dtype=self.dtype,
                                name=f"model_{2 + i}_2")(_masked(x, mask))
            mask = upsample_mask(mask, self.stride_t)
        x = nn.relu(
            conv(self.width, 3, padding=1, name=f"model_{2 + self.down_t}")(_masked(x, mask))
        )
        return conv(self.output_dim, 3, padding=1, name=f"model_{4 + self.down_t}")(
            _masked(x, mask)
        )
