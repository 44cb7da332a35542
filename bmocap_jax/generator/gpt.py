"""T2M-GPT's text-to-motion transformer (`Text2Motion_Transformer`) in Flax linen: exactly the
published architecture, parameter names that mirror the torch state dict, and incremental
decoding with an explicit key/value cache. `dtype` is the compute dtype (float32 or bfloat16):
params are float32 whatever it is; layer-norm statistics, the attention softmax and the logits
are float32. See docs/interop.md#the-generator-t2m-gpts-transformer-in-flax and
docs/generator.md#mixed-precision.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax import rng

Array = jax.Array

LN_EPS = 1e-5  # torch.nn.LayerNorm default (Flax's default is 1e-6)
_init = nn.initializers.normal(stddev=0.02)


@dataclasses.dataclass(frozen=True)
class GPTConfig:
    """Sizes of the transformer. `num_layers` is per half: the model has 2 x num_layers blocks."""

    num_codes: int = 512  # K: the VQ codebook size
    embed_dim: int = 1024  # E
    clip_dim: int = 512
    block_size: int = 51  # positions: the text slot + at most block_size - 1 tokens
    num_layers: int = 9
    n_head: int = 16
    fc_rate: int = 4
    dropout: float = 0.1

    @property
    def end_token(self) -> int:
        return self.num_codes

    @property
    def pad_token(self) -> int:
        return self.num_codes + 1

    @property
    def max_tokens(self) -> int:
        """Most tokens a sample can hold (50 for block 51, i.e. 200 frames)."""
        return self.block_size - 1

    def validate(self) -> GPTConfig:
        if self.embed_dim % self.n_head:
            raise ValueError(f"embed_dim {self.embed_dim} is not divisible by n_head {self.n_head}")
        if self.block_size < 2:
            raise ValueError(f"block_size must be at least 2, got {self.block_size}")
        return self


# T2M-GPT's README command for HumanML3D (228,415,488 torch parameters, 314 state-dict entries).
T2MGPT_README = GPTConfig()
# The Text2Motion_Transformer constructor defaults (for reference; not the released model).
T2MGPT_CTOR_DEFAULTS = GPTConfig(
    num_codes=1024, embed_dim=512, block_size=16, num_layers=2, n_head=8
)
# A tiny configuration for tests.
TINY = GPTConfig(
    num_codes=32, embed_dim=32, clip_dim=16, block_size=11, num_layers=1, n_head=4, fc_rate=2
)


def sinusoid_table(block_size: int, embed_dim: int) -> np.ndarray:
    """(block_size, E) float32: channel 2i = sin(p w_i), channel 2i + 1 = cos(p w_i)."""
    pos = np.arange(block_size, dtype=np.float64)[:, None]
    omega = np.exp(-np.arange(0, embed_dim, 2, dtype=np.float64) * (math.log(10000.0) / embed_dim))
    table = np.zeros((block_size, embed_dim), np.float64)
    table[:, 0::2] = np.sin(pos * omega)
    table[:, 1::2] = np.cos(pos * omega)[:, : embed_dim // 2]
    return table.astype(np.float32)


@jax.custom_vjp
def _matmul(x: Array, kernel: Array) -> Array:
    """x (N, in) @ kernel (in, out), with the kernel's gradient x^T g computed from a stored x^T
    when in < out: XLA:CPU runs (in, N) x (N, out) with the transposed operand read in place at
    about half the speed of the plain product (1024 x 4096 from N = 408 on a 2-core AMD EPYC:
    39 vs 22 ms). The values are the same products; only the operand layout changes (the
    paper-width step there: 4.56 -> 4.28 s)."""
    return x @ kernel


def _matmul_fwd(x, kernel):
    return x @ kernel, (x, kernel)


def _matmul_bwd(res, g):
    x, kernel = res
    dx = (g @ kernel.T).astype(x.dtype)
    if x.shape[1] < kernel.shape[1]:
        dk = jax.lax.optimization_barrier(x.T) @ g
    else:
        dk = x.T @ g
    return dx, dk.astype(kernel.dtype)


_matmul.defvjp(_matmul_fwd, _matmul_bwd)


def _dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    """nn.Dense's dot_general: the 2-D case through `_matmul`, anything else unchanged."""
    if lhs.ndim == 2 and rhs.ndim == 2 and dimension_numbers == (((1,), (0,)), ((), ())) \
            and precision is None and preferred_element_type is None:
        return _matmul(lhs, rhs)
    return jax.lax.dot_general(lhs, rhs, dimension_numbers, precision,
                               preferred_element_type=preferred_element_type)


class _FlatDense(nn.Dense):
    """nn.Dense (same parameters) as one 2-D matmul over all leading axes: XLA:CPU computes the
    kernel's gradient much faster as a plain (in, N) x (N, out) product than with the batch and
    time axes both contracted (benchmarks/bench_generator.py)."""

    dot_general: Any = _dot_general

    def __call__(self, x: Array) -> Array:
        y = super().__call__(x.reshape(-1, x.shape[-1]))
        return y.reshape(*x.shape[:-1], y.shape[-1])


def _dense(
    features: int, name: str | None = None, use_bias: bool = True, dtype: Any = jnp.float32
) -> nn.Dense:
    return _FlatDense(
        features, use_bias=use_bias, kernel_init=_init, bias_init=nn.initializers.zeros,
        dtype=dtype, param_dtype=jnp.float32, name=name,
    )


def _layer_norm(name: str | None = None, dtype: Any = jnp.float32) -> nn.LayerNorm:
    """torch's LayerNorm; Flax computes its statistics in float32 whatever `dtype` is."""
    return nn.LayerNorm(epsilon=LN_EPS, use_fast_variance=False, dtype=dtype,
                        param_dtype=jnp.float32, name=name)


@jax.custom_vjp
def stored_gradient(x: Array) -> Array:
    """Identity whose gradient is computed once and stored, for the residual stream entering each
    block. Without it XLA:CPU fuses the residual gradient of every later block into each block's
    backward fusions (their operand count grows 15 -> 256 down the 18 blocks), a cost quadratic
    in depth (the paper-width step on a 2-core AMD EPYC: 4.65 s without it, 4.40 s with it).
    The backward passes the gradient through a conditional on "all finite", which XLA cannot fuse
    across or remove; its other branch differs only where the gradient is already infinite
    (inf -> NaN). Only on the CPU backend: elsewhere it is the plain identity (a GPU conditional
    would wait on the host)."""
    return x


def _stored_gradient_fwd(x):
    return x, None


def _stored_gradient_bwd(_, g):
    if jax.default_backend() != "cpu":
        return (g,)
    finite = jnp.isfinite(jnp.max(jnp.abs(g)))
    return (jax.lax.cond(finite, lambda g: g, lambda g: jnp.where(jnp.isfinite(g), g, jnp.nan), g),)


stored_gradient.defvjp(_stored_gradient_fwd, _stored_gradient_bwd)


class Dropout(nn.Module):
    """Inverted dropout on the 'dropout' stream with 16-bit draws (rng.dropout_mask): the same
    contract as nn.Dropout with a quarter of the random-number work (the paper-width train step
    on a 2-core AMD EPYC: 4.95 -> 4.86 s)."""

    rate: float

    @nn.compact
    def __call__(self, x: Array, deterministic: bool = True) -> Array:
        if deterministic or self.rate == 0.0:
            return x
        keep, keep_prob = rng.dropout_mask(self.make_rng("dropout"), x.shape, self.rate)
        if keep_prob == 0.0:
            return jnp.zeros_like(x)
        return jnp.where(keep, x / keep_prob, jnp.zeros_like(x))


class CausalSelfAttention(nn.Module):
    """T2M-GPT's CausalCrossConditionalSelfAttention (its `mask` buffer is the causal mask)."""

    embed_dim: int
    n_head: int
    dropout: float = 0.1
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: Array, deterministic: bool = True, cache=None, position=None):
        """x (B, T, E) -> (y (B, T, E), cache). With a cache (k, v) each (B, block, H, D), x is the
        single position `position` and the cache comes back with it written in. The softmax is
        float32; the weights go back to the values' dtype for the weighted sum."""
        b, t, e = x.shape
        h = self.n_head
        d = e // h
        split = lambda y: y.reshape(b, t, h, d)  # noqa: E731
        q = split(_dense(e, "query", dtype=self.dtype)(x))
        k = split(_dense(e, "key", dtype=self.dtype)(x))
        v = split(_dense(e, "value", dtype=self.dtype)(x))
        if cache is None:
            keys, values = k, v
            mask = jnp.tril(jnp.ones((t, t), bool))
        else:
            keys = jax.lax.dynamic_update_slice(
                cache[0], k.astype(cache[0].dtype), (0, position, 0, 0)
            )
            values = jax.lax.dynamic_update_slice(
                cache[1], v.astype(cache[1].dtype), (0, position, 0, 0)
            )
            cache = (keys, values)
            mask = (jnp.arange(keys.shape[1]) <= position)[None, :]
        # the attention logits come out of the matmul in float32, whatever q and k are
        att = jnp.einsum("bqhd,bkhd->bhqk", q, keys, preferred_element_type=jnp.float32)
        att = jnp.where(mask[None, None], att * (1.0 / math.sqrt(d)), -jnp.inf)
        att = jax.nn.softmax(att, axis=-1).astype(values.dtype)
        att = Dropout(self.dropout)(att, deterministic=deterministic)
        y = jnp.einsum("bhqk,bkhd->bqhd", att, values).reshape(b, t, e)
        y = Dropout(self.dropout)(
            _dense(e, "proj", dtype=self.dtype)(y), deterministic=deterministic
        )
        return y, cache


class Block(nn.Module):
    """Pre-LN transformer block: x + Attn(LN1 x), then x + MLP(LN2 x)."""

    embed_dim: int
    n_head: int
    fc_rate: int = 4
    dropout: float = 0.1
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: Array, deterministic: bool = True, cache=None, position=None):
        x = stored_gradient(x)
        a, cache = CausalSelfAttention(
            self.embed_dim, self.n_head, self.dropout, self.dtype, name="attn"
        )(_layer_norm("ln1", self.dtype)(x), deterministic, cache, position)
        x = x + a
        m = _dense(self.fc_rate * self.embed_dim, "mlp_0", dtype=self.dtype)(
            _layer_norm("ln2", self.dtype)(x)
        )
        m = _dense(self.embed_dim, "mlp_2", dtype=self.dtype)(
            nn.gelu(m, approximate=False)
        )  # torch nn.GELU(): exact erf
        x = x + Dropout(self.dropout)(m, deterministic=deterministic)
        return x, cache


def _blocks(module: nn.Module, n: int) -> list[Block]:
    """Blocks assigned in setup as `self.blocks`: Flax names them blocks_0, blocks_1, ..."""
    return [
        Block(module.embed_dim, module.n_head, module.fc_rate, module.dropout, module.dtype)
        for _ in range(n)
    ]


class CrossCondTransBase(nn.Module):
    num_codes: int
    embed_dim: int
    clip_dim: int
    block_size: int
    num_layers: int
    n_head: int
    fc_rate: int
    dropout: float
    dtype: Any = jnp.float32

    def setup(self):
        self.tok_emb = nn.Embed(self.num_codes + 2, self.embed_dim, embedding_init=_init,
                                dtype=self.dtype, param_dtype=jnp.float32)
        self.cond_emb = _dense(self.embed_dim, dtype=self.dtype)
        self.blocks = _blocks(self, self.num_layers)

    def __call__(self, clip: Array, idx: Array, deterministic: bool = True) -> Array:
        cond = self.cond_emb(clip)[:, None, :]
        x = jnp.concatenate(
            [cond, self.tok_emb(idx).astype(cond.dtype)], axis=1
        )  # idx may be empty
        x = x + jnp.asarray(sinusoid_table(self.block_size, self.embed_dim))[: x.shape[1]].astype(
            x.dtype
        )
        for block in self.blocks:
            x, _ = block(x, deterministic)
        return x

    def step(self, token: Array, clip: Array, position: Array, caches):
        """One position: the text slot when position == 0, else tok_emb(token) -> (B, 1, E)."""
        cond = self.cond_emb(clip)
        x = jnp.where(position == 0, cond, self.tok_emb(token).astype(cond.dtype))[:, None, :]
        table = jnp.asarray(sinusoid_table(self.block_size, self.embed_dim))
        x = x + jax.lax.dynamic_slice_in_dim(table, position, 1, axis=0)[None].astype(x.dtype)
        new = []
        for block, cache in zip(self.blocks, caches):
            x, cache = block(x, True, cache, position)
            new.append(cache)
        return x, new


class CrossCondTransHead(nn.Module):
    num_codes: int
    embed_dim: int
    num_layers: int
    n_head: int
    fc_rate: int
    dropout: float
    dtype: Any = jnp.float32

    def setup(self):
        self.blocks = _blocks(self, self.num_layers)
        self.ln_f = _layer_norm(dtype=self.dtype)
        self.head = _dense(self.num_codes + 1, use_bias=False, dtype=self.dtype)

    def __call__(self, x: Array, deterministic: bool = True) -> Array:
        for block in self.blocks:
            x, _ = block(x, deterministic)
        return self.head(self.ln_f(x))

    def step(self, x: Array, position: Array, caches):
        new = []
        for block, cache in zip(self.blocks, caches):
            x, cache = block(x, True, cache, position)
            new.append(cache)
        return self.head(self.ln_f(x)), new


class Text2MotionTransformer(nn.Module):
    """(clip (B, clip_dim), codes (B, L), L <= block_size - 1) -> logits (B, L + 1, K + 1).

    Logit position j predicts token j: position 0 (the text slot) predicts the first code.
    Dropout needs a 'dropout' PRNG stream when `deterministic=False`. Logits are float32
    whatever the compute `dtype`.
    """

    num_codes: int = 512
    embed_dim: int = 1024
    clip_dim: int = 512
    block_size: int = 51
    num_layers: int = 9
    n_head: int = 16
    fc_rate: int = 4
    dropout: float = 0.1
    dtype: Any = jnp.float32  # compute dtype; params stay float32

    def setup(self):
        self.trans_base = CrossCondTransBase(
            self.num_codes,
            self.embed_dim,
            self.clip_dim,
            self.block_size,
            self.num_layers,
            self.n_head,
            self.fc_rate,
            self.dropout,
            self.dtype,
        )
        self.trans_head = CrossCondTransHead(
            self.num_codes, self.embed_dim, self.num_layers, self.n_head, self.fc_rate,
            self.dropout, self.dtype,
        )

    def __call__(self, clip: Array, idx: Array, deterministic: bool = True) -> Array:
        if idx.shape[1] > self.block_size - 1:
            raise ValueError(
                f"at most block_size - 1 = {self.block_size - 1} tokens, got {idx.shape[1]}"
            )
        out = self.trans_head(self.trans_base(clip, idx, deterministic), deterministic)
        return out.astype(jnp.float32)

    def step(self, token: Array, clip: Array, position: Array, cache: dict):
        """Logits (B, K + 1) at `position`, given the previous token (ignored at position 0)."""
        x, base = self.trans_base.step(token, clip, position, cache["trans_base"])
        logits, head = self.trans_head.step(x, position, cache["trans_head"])
        return logits[:, 0].astype(jnp.float32), {"trans_base": base, "trans_head": head}


def build_model(cfg: GPTConfig, dtype: Any = jnp.float32) -> Text2MotionTransformer:
    """The transformer of `cfg`, computing in `dtype` (float32 params either way)."""
    return Text2MotionTransformer(**dataclasses.asdict(cfg.validate()), dtype=dtype)


def init_cache(model: Text2MotionTransformer, batch: int, dtype=jnp.float32) -> dict:
    """Zero key/value caches: per block a pair (B, block_size, n_head, head_dim)."""
    d = model.embed_dim // model.n_head
    shape = (batch, model.block_size, model.n_head, d)
    pairs = lambda: [
        (jnp.zeros(shape, dtype), jnp.zeros(shape, dtype)) for _ in range(model.num_layers)
    ]  # noqa: E731
    return {"trans_base": pairs(), "trans_head": pairs()}


def init_params(model: Text2MotionTransformer, key: Array) -> dict:
    clip = jnp.zeros((1, model.clip_dim), jnp.float32)
    return model.init({"params": key}, clip, jnp.zeros((1, 1), jnp.int32))["params"]


def param_shapes(model: Text2MotionTransformer) -> dict:
    """Abstract params (jax.eval_shape: no memory is allocated)."""
    return jax.eval_shape(lambda: init_params(model, jax.random.key(0)))


@partial(jax.jit, static_argnames=("model",))
def logits(params: dict, clip: Array, idx: Array, model: Text2MotionTransformer) -> Array:
    """Eval-mode logits (B, L + 1, K + 1); one compile per (B, L)."""
    return model.apply({"params": params}, clip, idx)
