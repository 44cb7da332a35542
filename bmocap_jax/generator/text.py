"""Text encoders of the generator: CLIP's text tower in Flax (`encode_tokens`, `TextEncoder`, the
features T2M-GPT feeds its transformer) and `HashedTextEncoder`, an offline stand-in with the same
`encode(list_of_str) -> (N, dim)` interface for when no CLIP weights exist. See docs/generator.md.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import re
from collections.abc import Callable, Sequence
from typing import Protocol

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.errors import DataError

Array = jax.Array

LN_EPS = 1e-5  # torch.nn.LayerNorm default (Flax's default is 1e-6)
_HI = jax.lax.Precision.HIGHEST  # features are computed once and cached: full float32 matmuls


@dataclasses.dataclass(frozen=True)
class CLIPTextConfig:
    """Sizes of CLIP's text tower; the defaults are OpenAI's ViT-B/32 (63.2M parameters)."""

    vocab_size: int = 49408
    context_length: int = 77
    width: int = 512
    layers: int = 12
    heads: int = 8
    mlp_width: int = 2048
    embed_dim: int = 512  # columns of text_projection: the feature size

    def validate(self) -> CLIPTextConfig:
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by heads {self.heads}")
        if min(self.vocab_size, self.context_length, self.layers, self.mlp_width) < 1:
            raise ValueError(f"every size must be positive: {self}")
        return self


VIT_B_32 = CLIPTextConfig()
# A tiny tower for tests.
TINY = CLIPTextConfig(
    vocab_size=100, context_length=16, width=64, layers=2, heads=2, mlp_width=256, embed_dim=32
)


def quick_gelu(x: Array) -> Array:
    """OpenAI CLIP's activation: x * sigmoid(1.702 x)."""
    return x * jax.nn.sigmoid(1.702 * x)


def _dense(features: int, name: str) -> nn.Dense:
    return nn.Dense(features, precision=_HI, kernel_init=nn.initializers.normal(0.02), name=name)


def _layer_norm(name: str) -> nn.LayerNorm:
    return nn.LayerNorm(epsilon=LN_EPS, use_fast_variance=False, name=name)


class _Attention(nn.Module):
    """torch.nn.MultiheadAttention (packed in_proj) with a causal mask."""

    width: int
    heads: int

    @nn.compact
    def __call__(self, x: Array) -> Array:
        b, t, w = x.shape
        d = w // self.heads
        qkv = _dense(3 * w, "in_proj")(x).reshape(b, t, 3, self.heads, d)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, precision=_HI) / np.sqrt(d).astype(np.float32)
        causal = jnp.tril(jnp.ones((t, t), bool))
        logits = jnp.where(causal, logits, -jnp.inf)  # the diagonal is never masked
        y = jnp.einsum("bhqk,bkhd->bqhd", jax.nn.softmax(logits, axis=-1), v, precision=_HI)
        return _dense(w, "out_proj")(y.reshape(b, t, w))


class _MLP(nn.Module):
    width: int
    mlp_width: int

    @nn.compact
    def __call__(self, x: Array) -> Array:
        return _dense(self.width, "c_proj")(quick_gelu(_dense(self.mlp_width, "c_fc")(x)))


class _ResidualBlock(nn.Module):
    config: CLIPTextConfig

    @nn.compact
    def __call__(self, x: Array) -> Array:
        c = self.config
        x = x + _Attention(c.width, c.heads, name="attn")(_layer_norm("ln_1")(x))
        return x + _MLP(c.width, c.mlp_width, name="mlp")(_layer_norm("ln_2")(x))


class CLIPTextTower(nn.Module):
    """Token ids (B, T <= context_length) -> features (B, embed_dim) at the EOT position.

    EOT is the largest token id of a row (argmax, as CLIP does); the features are ln_final's output
    there times text_projection, not L2-normalised (`clip_model.encode_text`, what T2M-GPT uses).
    """

    config: CLIPTextConfig

    @nn.compact
    def __call__(self, tokens: Array) -> Array:
        c = self.config
        x = nn.Embed(
            c.vocab_size,
            c.width,
            embedding_init=nn.initializers.normal(0.02),
            name="token_embedding",
        )(tokens)
        pos = self.param(
            "positional_embedding", nn.initializers.normal(0.01), (c.context_length, c.width)
        )
        x = x + pos[: tokens.shape[1]]
        for i in range(c.layers):
            x = _ResidualBlock(c, name=f"resblocks_{i}")(x)
        x = _layer_norm("ln_final")(x)
        pooled = x[jnp.arange(x.shape[0]), jnp.argmax(tokens, axis=-1)]
        proj = self.param(
            "text_projection", nn.initializers.normal(c.width**-0.5), (c.width, c.embed_dim)
        )
        return jnp.matmul(pooled, proj, precision=_HI)


def init_params(config: CLIPTextConfig, key: Array) -> dict:
    """Random params of the tower (the 'params' collection)."""
    tokens = jnp.zeros((1, config.context_length), jnp.int32)
    return CLIPTextTower(config.validate()).init({"params": key}, tokens)["params"]


@functools.partial(jax.jit, static_argnames=("config",))
def encode_tokens(params: dict, tokens: Array, config: CLIPTextConfig = VIT_B_32) -> Array:
    """(B, T) int token ids -> (B, embed_dim) float32; one compile per (config, B, T)."""
    return CLIPTextTower(config).apply({"params": params}, tokens)


class TextEncoderLike(Protocol):
    """What the stages need of a text encoder."""

    kind: str  # "clip" | "hashed"
    name: str
    fingerprint: str  # identifies the weights or the rule: recorded with cached features
    dim: int

    def encode(self, texts: Sequence[str]) -> np.ndarray: ...


@dataclasses.dataclass
class TextEncoder:
    """CLIP's text tower with its params, config and tokenizer (the one inference wrapper).

    `tokenizer` maps a list of captions to (N, context_length) int ids; `encode` runs the tower
    in padded batches of exactly `batch_size` rows, so any number of captions reuses one compiled
    program and a caption's row does not depend on which other captions share its batch.
    """

    params: dict
    config: CLIPTextConfig
    tokenizer: Callable[[Sequence[str]], np.ndarray]
    batch_size: int = 32
    name: str = "clip"
    fingerprint: str = ""
    kind: str = "clip"
    meta: dict = dataclasses.field(default_factory=dict)  # e.g. the source file and its format

    def __post_init__(self):
        self.params = jax.device_put(self.params)  # once, not on every batch

    @property
    def dim(self) -> int:
        return self.config.embed_dim

    def tokenize(self, texts: Sequence[str]) -> np.ndarray:
        tokens = np.asarray(self.tokenizer(list(texts)))
        if tokens.shape != (len(texts), self.config.context_length):
            raise ValueError(
                f"tokenizer gave shape {tokens.shape}, expected "
                f"({len(texts)}, {self.config.context_length})"
            )
        return tokens.astype(np.int32)

    def encode_ids(self, tokens) -> np.ndarray:
        """(N, context_length) ids -> (N, embed_dim) float32 numpy, in batches of batch_size."""
        tokens = np.asarray(tokens, np.int32)
        n, b = tokens.shape[0], self.batch_size
        out = np.zeros((n, self.dim), np.float32)
        for start in range(0, n, b):
            chunk = tokens[start : start + b]
            padded = np.zeros((b, tokens.shape[1]), np.int32)
            padded[: len(chunk)] = chunk
            feats = encode_tokens(self.params, jnp.asarray(padded), self.config)
            out[start : start + len(chunk)] = np.asarray(feats)[: len(chunk)]
        return out

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        """Captions -> (N, embed_dim) float32 numpy (not normalised)."""
        if isinstance(texts, str):
            raise TypeError("encode takes a list of captions, not one str")
        if len(texts) == 0:
            return np.zeros((0, self.dim), np.float32)
        return self.encode_ids(self.tokenize(texts))


# --------------------------------------------------------------------------------------------
# The offline encoder

HASHED_DIM = 512
HASHED_BIGRAM_WEIGHT = 0.5
HASHED_RULE = "bmocap-hashed-text-v1"
_WORD = re.compile(r"[a-z0-9]+")


def hashed_words(text: str) -> list[str]:
    """The words of a caption: maximal runs of [a-z0-9] in its lowercased text."""
    return _WORD.findall(text.lower())


@functools.lru_cache(maxsize=1 << 16)
def hashed_vector(item: str, dim: int = HASHED_DIM) -> np.ndarray:
    """The fixed unit vector (float64) of a word ('w:' + word) or bigram ('b:' + w1 + ' ' + w2).

    u_i = (b_i + 0.5) / 2**31 - 1 with b = the SHAKE-256 digest of the UTF-8 item, 4 * dim bytes
    read as little-endian uint32; the vector is u / |u|. Independent of Python's hash seed,
    platform and numpy version.
    """
    raw = hashlib.shake_256(item.encode("utf-8")).digest(4 * dim)
    u = (np.frombuffer(raw, "<u4").astype(np.float64) + 0.5) / 2.0**31 - 1.0
    v = u / np.linalg.norm(u)
    v.setflags(write=False)  # cached: shared between callers
    return v


@dataclasses.dataclass(frozen=True)
class HashedTextEncoder:
    """Offline caption features from hashed words: no weights, no training, no downloads.

    With words w_1..w_n (`hashed_words`): v = mean_i h('w:' w_i) + 0.5 * mean_i h('b:' w_i ' '
    w_{i+1}) (the bigram term is absent for one word), output v / |v| as float32, so every row has
    unit L2 norm. The bigram term makes word order matter. Meant for the embedded dataset and
    tests; it is not CLIP (features are not comparable with CLIP's) and shares nothing with the
    evaluator's text encoder, so conditioning on it cannot leak into R-precision or
    matching-score metrics.
    """

    dim: int = HASHED_DIM
    bigram_weight: float = HASHED_BIGRAM_WEIGHT
    kind: str = "hashed"

    @property
    def name(self) -> str:
        return f"hashed-{self.dim}"

    @property
    def fingerprint(self) -> str:
        rule = f"{HASHED_RULE}|shake_256|dim={self.dim}|bigram_weight={self.bigram_weight!r}"
        return hashlib.sha256(rule.encode()).hexdigest()

    def encode_one(self, text: str, index: int = 0) -> np.ndarray:
        if not isinstance(text, str):
            raise DataError(f"caption {index}: expected a str, got {type(text).__name__}")
        words = hashed_words(text)
        if not words:
            raise DataError(f"caption {index}: {text!r} has no words (letters or digits)")
        v = np.mean([hashed_vector("w:" + w, self.dim) for w in words], axis=0)
        if len(words) > 1:
            pairs = [f"b:{a} {b}" for a, b in zip(words[:-1], words[1:])]
            v = v + self.bigram_weight * np.mean([hashed_vector(p, self.dim) for p in pairs], 0)
        return (v / np.linalg.norm(v)).astype(np.float32)

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        """Captions -> (N, dim) float32, unit rows."""
        if isinstance(texts, str):
            raise TypeError("encode takes a list of captions, not one str")
        out = np.zeros((len(texts), self.dim), np.float32)
        for i, text in enumerate(texts):
            out[i] = self.encode_one(text, i)
        return out
