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
        if self.dtype is not None:
            x = x.astype(self.dtype)
        in_features = x.shape[-1]
        fan_in = in_features * self.kernel_size
        bound = 1.0 / float(fan_in) ** 0.5
        uniform = lambda key, shape: jax.random.uniform(key, shape, jnp.float32, -bound, bound)  # noqa: E731
        kernel = self.param("kernel", uniform, (self.kernel_size, in_features, self.features))
        bias = self.param("bias", uniform, (self.features,))
        y = jax.lax.conv_general_dilated(
            x,
            kernel.astype(x.dtype),
            window_strides=(self.stride,),
            padding=[(self.padding, self.padding)],
            rhs_dilation=(self.dilation,),
            dimension_numbers=("NWC", "WIO", "NWC"),
        )
        return y + bias.astype(x.dtype)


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
            x = jnp.repeat(x, self.stride_t, axis=1)  # nearest-neighbour upsampling
            mask = upsample_mask(mask, self.stride_t)
            x = conv(self.width, 3, padding=1, name=f"model_{2 + i}_2")(_masked(x, mask))
        x = nn.relu(
            conv(self.width, 3, padding=1, name=f"model_{2 + self.down_t}")(_masked(x, mask))
        )
        return conv(self.output_dim, 3, padding=1, name=f"model_{4 + self.down_t}")(
            _masked(x, mask)
        )
