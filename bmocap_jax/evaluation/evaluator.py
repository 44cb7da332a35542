"""The text-motion matching evaluator of Guo et al. (2022) in Flax linen: movement, motion and
text encoders with PyTorch-parameterised GRUs (converted weights reproduce the torch numbers),
the training-only movement decoder, and the functional `embed_motions` / `embed_texts`.
Architecture details: docs/evaluation.md ("The evaluator").
"""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.configs.evaluator import EvaluatorModelConfig

Array = jax.Array

xavier = nn.initializers.xavier_normal()
zeros = nn.initializers.zeros


def leaky(x: Array) -> Array:
    return nn.leaky_relu(x, 0.2)


def _uniform(scale: float):
    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -scale, scale)

    return init


class GRUDirection(nn.Module):
    """One direction of a single-layer GRU in PyTorch's parameterisation.

    Params: w_ih (in, 3H), w_hh (H, 3H), b_ih (3H,), b_hh (3H,), gate order r, z, n.
    """

    hidden: int
    reverse: bool = False

    @nn.compact
    def __call__(self, x: Array, lengths: Array, h0: Array) -> Array:
        """x (B, T, in), lengths (B,), h0 (B, H) -> final hidden (B, H)."""
        h = self.hidden
        init = _uniform(1.0 / float(h) ** 0.5)
        w_ih = self.param("w_ih", init, (x.shape[-1], 3 * h))
        w_hh = self.param("w_hh", init, (h, 3 * h))
        b_ih = self.param("b_ih", init, (3 * h,))
        b_hh = self.param("b_hh", init, (3 * h,))
        gi = jnp.einsum("bti,ig->tbg", x, w_ih) + b_ih  # all input projections at once
        t_idx = jnp.arange(x.shape[1])
        valid = t_idx[:, None] < lengths[None, :]  # (T, B)

        def step(state, inputs):
            g, keep = inputs
            gh = state @ w_hh + b_hh
            r = jax.nn.sigmoid(g[:, :h] + gh[:, :h])
            z = jax.nn.sigmoid(g[:, h : 2 * h] + gh[:, h : 2 * h])
            n = jnp.tanh(g[:, 2 * h :] + r * gh[:, 2 * h :])
            new = (1.0 - z) * n + z * state
            return jnp.where(keep[:, None], new, state), None

        final, _ = jax.lax.scan(step, h0, (gi, valid), reverse=self.reverse)
        return final


class BiGRU(nn.Module):
    """Bidirectional GRU over variable lengths with a learned initial state `hidden` (2, H)."""

    hidden: int

    @nn.compact
    def __call__(self, x: Array, lengths: Array) -> Array:
        """x (B, T, in), lengths (B,) -> (B, 2H) = [last forward state, last backward state]."""
        h0 = self.param("hidden", nn.initializers.normal(1.0), (2, self.hidden))
        b = x.shape[0]
        lengths = jnp.asarray(lengths, jnp.int32)
        fwd = GRUDirection(self.hidden, name="forward")(
            x, lengths, jnp.broadcast_to(h0[0], (b, self.hidden))
        )
        bwd = GRUDirection(self.hidden, reverse=True, name="backward")(
            x, lengths, jnp.broadcast_to(h0[1], (b, self.hidden))
        )
        return jnp.concatenate([fwd, bwd], axis=-1)


class OutputNet(nn.Module):
    """Linear -> LayerNorm(eps 1e-5) -> LeakyReLU 0.2 -> Linear."""

    hidden: int
    out: int

    @nn.compact
    def __call__(self, x: Array) -> Array:
        x = nn.Dense(self.hidden, kernel_init=xavier, bias_init=zeros, name="linear_0")(x)
        x = nn.LayerNorm(epsilon=1e-5, name="norm")(x)
        x = leaky(x)
        return nn.Dense(self.out, kernel_init=xavier, bias_init=zeros, name="linear_1")(x)


class MovementConvEncoder(nn.Module):
    hidden: int = 512
    latent: int = 512
    dropout: float = 0.2

    @nn.compact
    def __call__(self, x: Array, deterministic: bool = True) -> Array:
        """(B, T, dim_pose - 4) -> (B, T // 4, latent)."""
        for i, width in enumerate((self.hidden, self.latent)):
            x = nn.Conv(
                width,
                (4,),
                strides=(2,),
                padding=((1, 1),),
                kernel_init=xavier,
                bias_init=zeros,
                name=f"conv_{i}",
            )(x)
            x = nn.Dropout(self.dropout)(x, deterministic=deterministic)
            x = leaky(x)
        return nn.Dense(self.latent, kernel_init=xavier, bias_init=zeros, name="out_net")(x)


class MovementConvDecoder(nn.Module):
    """Training partner of the movement encoder: (B, T/4, latent) -> (B, T, dim_pose)."""

    hidden: int = 512
    out: int = 263

    @nn.compact
    def __call__(self, z: Array) -> Array:
        x = nn.ConvTranspose(
            self.hidden, (4,), strides=(2,), padding="SAME", kernel_init=xavier, name="deconv_0"
        )(z)
        x = leaky(x)
        x = nn.ConvTranspose(
            self.out, (4,), strides=(2,), padding="SAME", kernel_init=xavier, name="deconv_1"
        )(x)
        x = leaky(x)
        return nn.Dense(self.out, kernel_init=xavier, bias_init=zeros, name="out_net")(x)


class MotionEncoderBiGRUCo(nn.Module):
    hidden: int = 1024
    out: int = 512

    @nn.compact
    def __call__(self, movements: Array, lengths: Array) -> Array:
        """movements (B, T', latent), lengths (B,) in movement steps -> (B, out)."""
        x = nn.Dense(self.hidden, kernel_init=xavier, bias_init=zeros, name="input_emb")(movements)
        last = BiGRU(self.hidden, name="gru")(x, lengths)
        return OutputNet(self.hidden, self.out, name="output_net")(last)


class TextEncoderBiGRUCo(nn.Module):
    dim_word: int = 300
    hidden: int = 512
    out: int = 512

    @nn.compact
    def __call__(self, word_vecs: Array, pos_onehot: Array, cap_lens: Array) -> Array:
        """word_vecs (B, L, dim_word), pos_onehot (B, L, 15), cap_lens (B,) -> (B, out)."""
        pos = nn.Dense(self.dim_word, kernel_init=xavier, bias_init=zeros, name="pos_emb")(
            pos_onehot
        )
        x = nn.Dense(self.hidden, kernel_init=xavier, bias_init=zeros, name="input_emb")(
            word_vecs + pos
        )
        last = BiGRU(self.hidden, name="gru")(x, cap_lens)
        return OutputNet(self.hidden, self.out, name="output_net")(last)


class TextMotionEvaluator(nn.Module):
    """The three encoders together: params {'movement_encoder', 'motion_encoder',
    'text_encoder'}."""

    dim_pose: int = 263
    dim_word: int = 300
    dim_pos_ohot: int = 15
    dim_movement_enc_hidden: int = 512
    dim_movement_latent: int = 512
    dim_text_hidden: int = 512
    dim_motion_hidden: int = 1024
    dim_coemb_hidden: int = 512
    unit_length: int = 4

    def setup(self):
        self.movement_encoder = MovementConvEncoder(
            self.dim_movement_enc_hidden, self.dim_movement_latent
        )
        self.motion_encoder = MotionEncoderBiGRUCo(self.dim_motion_hidden, self.dim_coemb_hidden)
        self.text_encoder = TextEncoderBiGRUCo(
            self.dim_word, self.dim_text_hidden, self.dim_coemb_hidden
        )

    def movements(self, features_norm: Array, deterministic: bool = True) -> Array:
        """(B, T, dim_pose) normalised -> (B, T // 4, latent); the last 4 (foot contact) dims are
        dropped."""
        return self.movement_encoder(
            features_norm[..., : self.dim_pose - 4], deterministic=deterministic
        )

    def embed_movements(self, movements: Array, lengths: Array) -> Array:
        """Motion embedding from movement features; lengths in frames (divided by unit_length)."""
        return self.motion_encoder(movements, jnp.asarray(lengths, jnp.int32) // self.unit_length)

    def embed_motions(self, features_norm: Array, lengths: Array) -> Array:
        return self.embed_movements(self.movements(features_norm), lengths)

    def embed_texts(self, word_vecs: Array, pos_onehot: Array, cap_lens: Array) -> Array:
        return self.text_encoder(word_vecs, pos_onehot, cap_lens)

    def __call__(self, features_norm, lengths, word_vecs, pos_onehot, cap_lens):
        return self.embed_motions(features_norm, lengths), self.embed_texts(
            word_vecs, pos_onehot, cap_lens
        )


OFFICIAL = TextMotionEvaluator()


def build_model(**sizes) -> TextMotionEvaluator:
    """A `TextMotionEvaluator` with the given sizes (official ones for the rest)."""
    return TextMotionEvaluator(**sizes)


def model_from_config(cfg: EvaluatorModelConfig) -> TextMotionEvaluator:
    """The `TextMotionEvaluator` of a model config (the sizes saved in an evaluator folder)."""
    return TextMotionEvaluator(**dataclasses.asdict(cfg))


def torch_like_init(module: nn.Module, key: Array, *args, **kwargs) -> dict:
    """Parameters of `module` drawn on the host like PyTorch initialises the reference networks.

    Linear and convolution kernels: xavier normal (std sqrt(2 / (fan_in + fan_out)), not
    truncated); biases 0; LayerNorm scale 1, bias 0; GRU weights and biases uniform(+-1/sqrt(H));
    learned initial hidden states standard normal. Shapes come from `jax.eval_shape` (nothing is
    compiled), values from a numpy Generator seeded by the key's data, so this is fast and
    deterministic per key.
    """
    shapes = jax.eval_shape(lambda: module.init(jax.random.key(0), *args, **kwargs))["params"]
    seed = [int(v) for v in np.asarray(jax.random.key_data(key)).ravel()]
    rng = np.random.default_rng(seed)

    def leaf(path, spec) -> np.ndarray:
        name = path[-1].key
        shape = tuple(spec.shape)
        if name == "kernel":
            receptive = int(np.prod(shape[:-2])) if len(shape) > 2 else 1
            std = (2.0 / (receptive * (shape[-2] + shape[-1]))) ** 0.5
            return rng.normal(0.0, std, shape)
        if name in ("w_ih", "w_hh", "b_ih", "b_hh"):
            bound = 1.0 / (shape[-1] // 3) ** 0.5
            return rng.uniform(-bound, bound, shape)
        if name == "hidden":
            return rng.standard_normal(shape)
        if name == "scale":
            return np.ones(shape)
        if name == "bias":
            return np.zeros(shape)
        raise ValueError(f"no initialisation rule for parameter {jax.tree_util.keystr(path)}")

    return jax.tree_util.tree_map_with_path(lambda p, s: jnp.asarray(leaf(p, s), s.dtype), shapes)


def _example_inputs(model: TextMotionEvaluator, frames: int = 16, words: int = 6) -> tuple:
    return (
        jnp.zeros((1, frames, model.dim_pose)),
        jnp.array([frames]),
        jnp.zeros((1, words, model.dim_word)),
        jnp.zeros((1, words, model.dim_pos_ohot)),
        jnp.array([words]),
    )


def param_shapes(model: TextMotionEvaluator) -> dict:
    """The params tree as ShapeDtypeStructs (nothing computed)."""
    return jax.eval_shape(lambda: model.init(jax.random.key(0), *_example_inputs(model)))["params"]


def init_params(model: TextMotionEvaluator, key: Array) -> dict:
    """Random evaluator parameters (see `torch_like_init`)."""
    return torch_like_init(model, key, *_example_inputs(model))


@functools.partial(jax.jit, static_argnames="model")
def embed_motions(
    params: dict, features_norm: Array, lengths: Array, model: TextMotionEvaluator = OFFICIAL
) -> Array:
    """(B, T, dim_pose) normalised features (zero-padded after `lengths` frames) ->
    (B, dim_coemb)."""
    return model.apply(
        {"params": params}, features_norm, lengths, method=TextMotionEvaluator.embed_motions
    )


@functools.partial(jax.jit, static_argnames="model")
def embed_texts(
    params: dict,
    word_vecs: Array,
    pos_onehot: Array,
    cap_lens: Array,
    model: TextMotionEvaluator = OFFICIAL,
) -> Array:
    """(B, L, dim_word) word vectors, (B, L, 15) POS one-hot, (B,) lengths -> (B, dim_coemb)."""
    return model.apply(
        {"params": params}, word_vecs, pos_onehot, cap_lens, method=TextMotionEvaluator.embed_texts
    )
