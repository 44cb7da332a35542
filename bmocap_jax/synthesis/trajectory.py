"""Trajectory recovery (paper, Methods "Trajectory Recovery"): a transformer from the 259 body
features to the 4 root features, its input transform, loss and errors (pure jnp), and the
loaded-model wrapper `TrajectoryModel` with `recover_trajectory`. The global path is the codec's
own integration. See docs/trajectory.md#the-model (inputs, row 0 and the last row).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from functools import partial
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.configs.base import checked_compute_dtype
from bmocap_jax.configs.trajectory import ModelConfig, TrajectoryConfig
from bmocap_jax.data.sources import bucket_length
from bmocap_jax.errors import DataError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.features.humanml3d import FEATURE_DIM, LAYOUT
from bmocap_jax.features.normalization import Normalizer
from bmocap_jax.skeleton import rotations as rot

Array = jax.Array
ROOT_DIM = LAYOUT.root.stop - LAYOUT.root.start  # 4
BODY_DIM = LAYOUT.body.stop - LAYOUT.body.start  # 259
ROOT_GROUPS = ("root_rot_velocity", "root_linear_velocity", "root_height")
BODY_GROUPS = ("ric", "rot6d", "local_velocity", "foot_contact")


def body_slice(name: str) -> slice:
    """Slice of a body group inside the 259 body features (the full-layout slice shifted by 4)."""
    if name not in BODY_GROUPS:
        raise ValueError(f"unknown body group {name!r}; groups are {', '.join(BODY_GROUPS)}")
    full = LAYOUT.groups()[name]
    return slice(full.start - LAYOUT.body.start, full.stop - LAYOUT.body.start)


def root_dims(groups: Sequence[str]) -> np.ndarray:
    """Boolean (4,) selecting the root dims of the named root groups."""
    sel = np.zeros((ROOT_DIM,), bool)
    for name in groups:
        if name not in ROOT_GROUPS:
            raise ValueError(f"unknown root group {name!r}; groups are {', '.join(ROOT_GROUPS)}")
        sel[LAYOUT.groups()[name]] = True
    return sel


def relative_velocity_body(body: Array) -> Array:
    """(..., 259) body features with the root joint's local velocity subtracted from every
    joint's."""
    sl = body_slice("local_velocity")
    vel = body[..., sl].reshape(body.shape[:-1] + (-1, 3))
    vel = vel - vel[..., :1, :]
    return jnp.concatenate(
        [body[..., : sl.start], vel.reshape(body.shape[:-1] + (-1,)), body[..., sl.stop :]], axis=-1
    )


def transform_features(features: Array, relative_velocity: bool = True) -> Array:
    """(..., 263) features with the body input transform applied (root features unchanged)."""
    if not relative_velocity:
        return features
    return jnp.concatenate(
        [features[..., LAYOUT.root], relative_velocity_body(features[..., LAYOUT.body])], axis=-1
    )


def model_inputs(
    body: Array, normalizer: Normalizer, relative_velocity: bool = True, dropped: Sequence[str] = ()
) -> Array:
    """Unnormalised body (..., 259) -> the model's normalised inputs (..., 259).

    `normalizer` holds 263-dim statistics of *transformed* features (`transform_features`).
    """
    x = relative_velocity_body(body) if relative_velocity else body
    x = (x - normalizer.mean[LAYOUT.body]) / normalizer.std[LAYOUT.body]
    for name in dropped:
        sl = body_slice(name)
        x = x.at[..., sl].set(0.0)
    return x


def sinusoidal_encoding(length: int, dim: int, base: float = 10000.0) -> Array:
    """(length, dim) sin/cos positional encoding (even dims sin, odd dims cos)."""
    pos = np.arange(length, dtype=np.float64)[:, None]
    freq = np.exp(-np.log(base) * (np.arange(0, dim, 2, dtype=np.float64) / dim))[None, :]
    enc = np.zeros((length, dim), np.float64)
    enc[:, 0::2] = np.sin(pos * freq)
    enc[:, 1::2] = np.cos(pos * freq)[:, : dim // 2]
    return jnp.asarray(enc, jnp.float32)


class EncoderBlock(nn.Module):
    """Pre-LN transformer block: x + MHA(LN(x)), then x + MLP(LN(x))."""

    width: int
    heads: int
    mlp_dim: int
    dropout: float = 0.0
    # compute dtype: params, LayerNorm statistics and the softmax are float32 whatever it is
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: Array, attn_mask: Array | None, train: bool) -> Array:
        kw = dict(dtype=self.dtype, param_dtype=jnp.float32)
        h = nn.LayerNorm(name="ln_attn", **kw)(x)
        h = nn.MultiHeadDotProductAttention(
            num_heads=self.heads, qkv_features=self.width, dropout_rate=self.dropout,
            force_fp32_for_softmax=True, name="attn", **kw,
        )(h, mask=attn_mask, deterministic=not train)
        x = x + nn.Dropout(self.dropout)(h, deterministic=not train)
        h = nn.LayerNorm(name="ln_mlp", **kw)(x)
        h = nn.Dense(self.mlp_dim, name="mlp_in", **kw)(h)
        h = nn.gelu(h)
        h = nn.Dense(self.width, name="mlp_out", **kw)(h)
        return x + nn.Dropout(self.dropout)(h, deterministic=not train)


class TrajectoryTransformer(nn.Module):
    """Normalised body features (B, T, 259) -> normalised root features (B, T, 4).

    `mask` (B, T) marks valid rows: padded rows are never attended to, so a clip's valid outputs
    do not depend on its padding, and padded outputs are 0. `causal=True` limits attention to
    past rows. The head is LayerNorm -> Dense(head_hidden) -> GELU -> Dense(4) (Dense(4) alone
    when head_hidden is 0); its last layer starts at zero, so an untrained model predicts the
    training mean of every root feature. `dtype` is the compute dtype (float32 or bfloat16);
    params and the output are float32.
    """

    width: int = 256
    depth: int = 4
    heads: int = 4
    mlp_dim: int = 1024
    head_hidden: int = 128
    dropout: float = 0.1
    causal: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, body: Array, mask: Array | None = None, train: bool = False) -> Array:
        b, t, _ = body.shape
        kw = dict(dtype=self.dtype, param_dtype=jnp.float32)
        valid = jnp.ones((b, t), bool) if mask is None else mask.astype(bool)
        x = jnp.where(valid[..., None], body, 0.0)
        x = nn.Dense(self.width, name="input_proj", **kw)(x)
        x = x + sinusoidal_encoding(t, self.width)[None].astype(x.dtype)
        x = nn.Dropout(self.dropout)(x, deterministic=not train)
        attn_mask = valid[:, None, None, :]  # (B, 1, query 1, key T)
        if self.causal:
            attn_mask = attn_mask & nn.make_causal_mask(jnp.ones((b, t), bool), dtype=bool)
        for i in range(self.depth):
            x = EncoderBlock(
                self.width, self.heads, self.mlp_dim, self.dropout, self.dtype, name=f"block_{i}"
            )(x, attn_mask, train)
        x = nn.LayerNorm(name="ln_out", **kw)(x)
        if self.head_hidden:
            x = nn.gelu(nn.Dense(self.head_hidden, name="head_hidden", **kw)(x))
        out = nn.Dense(ROOT_DIM, kernel_init=nn.initializers.zeros, name="head_out", **kw)(x)
        return jnp.where(valid[..., None], out.astype(jnp.float32), 0.0)


@partial(jax.jit, static_argnames=("model", "relative_velocity", "dropped"))
def predict_root(
    params,
    body_features: Array,
    mask: Array | None,
    *,
    model: TrajectoryTransformer,
    normalizer: Normalizer,
    relative_velocity: bool = True,
    dropped: tuple[str, ...] = (),
) -> Array:
    """Unnormalised body features (B, T, 259) -> unnormalised root features (B, T, 4), eval mode.

    Rows where `mask` is False come back as 0.
    """
    x = model_inputs(
        jnp.asarray(body_features, jnp.float32), normalizer, relative_velocity, dropped
    )
    out = model.apply({"params": params}, x, mask, train=False)
    root = out * normalizer.std[LAYOUT.root] + normalizer.mean[LAYOUT.root]
    if mask is not None:
        root = jnp.where(mask[..., None], root, 0.0)
    return root


def assemble_features(root: Array, body: Array) -> Array:
    """Root (..., T, 4) and body (..., T, 259) -> features (..., T, 263) in layout order."""
    return jnp.concatenate([root, body], axis=-1)


def integrate_trajectory(features: Array) -> tuple[Array, Array]:
    """Features (..., T, 263) -> (heading quats (..., T, 4), root positions (..., T, 3)).

    The codec's integration: heading of frame t from the yaw rates of rows 0..t-1, positions
    from the accumulated root XZ steps rotated by the inverse heading, y = the stored height.
    """
    return codec.root_rotation_and_position(features)


def zero_velocity_root(shape: tuple[int, ...], height: Array | float) -> Array:
    """The zero-velocity baseline: root rows (..., T, 4) of yaw rate 0, velocity 0 and `height`
    (a scalar, or per clip (..., 1))."""
    root = jnp.zeros(tuple(shape) + (ROOT_DIM,), jnp.float32)
    return root.at[..., LAYOUT.root_height.start].set(
        jnp.broadcast_to(jnp.asarray(height, jnp.float32), shape)
    )


def root_loss(
    pred: Array,
    target: Array,
    mask: Array,
    normalizer: Normalizer,
    *,
    kind: str = "l1_smooth",
    beta: float = 1.0,
    dim_weights: Array | None = None,
    trajectory_weight: float = 0.0,
) -> tuple[Array, dict]:
    """Loss of normalised root predictions (B, T, 4) against unnormalised target root rows.

    feature term: smooth-L1 / L1 / L2 per normalised root dim, weighted by `dim_weights`, mean
    over valid rows. trajectory term (metres): mean planar distance between the positions
    integrated from the denormalised prediction and from the target over the window (both start
    at the origin facing +Z), weighted by `trajectory_weight`.
    """
    mean, std = normalizer.mean[LAYOUT.root], normalizer.std[LAYOUT.root]
    tgt = (target - mean) / std
    diff = pred - tgt
    if kind == "l1_smooth":
        ad = jnp.abs(diff)
        err = jnp.where(ad < beta, 0.5 * diff**2 / beta, ad - 0.5 * beta)
    elif kind == "l1":
        err = jnp.abs(diff)
    elif kind == "l2":
        err = diff**2
    else:
        raise ValueError(f"loss kind must be l1_smooth, l1 or l2, got {kind!r}")
    w = (
        jnp.ones((ROOT_DIM,), jnp.float32)
        if dim_weights is None
        else jnp.asarray(dim_weights, jnp.float32)
    )
    m = mask.astype(jnp.float32)
    count = jnp.maximum(jnp.sum(m), 1.0)
    per_dim = jnp.sum(err * m[..., None], axis=(0, 1)) / count  # (4,)
    feature = jnp.sum(per_dim * w) / jnp.sum(w)
    _, pos_pred = codec.root_rotation_and_position(pred * std + mean)
    _, pos_true = codec.root_rotation_and_position(target)
    planar = jnp.sqrt(jnp.sum((pos_pred - pos_true)[..., jnp.array([0, 2])] ** 2, axis=-1) + 1e-12)
    trajectory = jnp.sum(planar * m) / count
    total = feature + trajectory_weight * trajectory
    parts = {
        "feature_loss": feature,
        "trajectory_loss_m": trajectory,
        "yaw_rate_loss": per_dim[LAYOUT.root_rot_velocity.start],
        "velocity_loss": jnp.mean(per_dim[LAYOUT.root_linear_velocity]),
        "height_loss": per_dim[LAYOUT.root_height.start],
    }
    return total, parts


def trajectory_errors(pred_features: Array, true_features: Array, mask: Array) -> dict[str, Array]:
    """Per-clip error sums (B,) of whole-clip integrated trajectories (pool them over frames).

    position_m: 3-D root position distance; planar_m: XZ distance; heading_deg: angle between
    the headings; height_m: |height difference|; each summed over valid frames. final_planar_m:
    the XZ distance at the last valid frame (drift); true_path_m: the ground-truth path length
    (XZ); frames: valid frames per clip.
    """
    h_pred, p_pred = codec.root_rotation_and_position(pred_features)
    h_true, p_true = codec.root_rotation_and_position(true_features)
    m = mask.astype(jnp.float32)
    d = p_pred - p_true
    position = jnp.linalg.norm(d, axis=-1)
    planar = jnp.linalg.norm(d[..., jnp.array([0, 2])], axis=-1)
    heading = jnp.degrees(rot.rotation_angle(rot.qmul(h_pred, rot.qinv(h_true))))
    height = jnp.abs(d[..., 1])
    last = jnp.maximum(jnp.sum(mask, axis=-1).astype(jnp.int32) - 1, 0)
    final = jnp.take_along_axis(planar, last[:, None], axis=-1)[:, 0]
    return {
        "position_m": jnp.sum(position * m, -1),
        "planar_m": jnp.sum(planar * m, -1),
        "heading_deg": jnp.sum(heading * m, -1),
        "height_m": jnp.sum(height * m, -1),
        "final_planar_m": jnp.where(jnp.sum(m, -1) > 0, final, 0.0),
        "true_path_m": jnp.sum(
            jnp.linalg.norm(jnp.diff(p_true[..., jnp.array([0, 2])], axis=-2), axis=-1)
            * m[..., 1:],
            -1,
        ),
        "frames": jnp.sum(m, -1),
    }


# --------------------------------------------------------------------------------------------
# The trained model


def build_model(cfg: ModelConfig) -> TrajectoryTransformer:
    """The transformer of `cfg`, computing in `cfg.compute_dtype` (params stay float32)."""
    return TrajectoryTransformer(
        width=cfg.width,
        depth=cfg.depth,
        heads=cfg.heads,
        mlp_dim=cfg.mlp_dim,
        head_hidden=cfg.head_hidden,
        dropout=cfg.dropout,
        causal=cfg.causal,
        dtype=jnp.dtype(checked_compute_dtype(cfg.compute_dtype)),
    )


@dataclasses.dataclass
class TrajectoryModel:
    """A trained trajectory model: module, params, normaliser and config, with batched, bucketed
    (no recompile per length) root prediction."""

    model: TrajectoryTransformer
    params: dict
    normalizer: Normalizer
    config: TrajectoryConfig

    def predict_root_padded(self, body: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Already padded (B, T, 259) body and (B, T) mask -> root rows (B, T, 4), one jitted
        call."""
        out = predict_root(
            self.params,
            jnp.asarray(body, jnp.float32),
            jnp.asarray(mask, bool),
            model=self.model,
            normalizer=self.normalizer,
            relative_velocity=self.config.model.relative_velocity,
            dropped=tuple(self.config.model.dropped_inputs),
        )
        return np.asarray(out)

    def predict_root(
        self,
        body: np.ndarray,
        mask: np.ndarray | None = None,
        *,
        batch_size: int = 32,
        bucket: int = 64,
    ) -> np.ndarray:
        """Unnormalised body (B, T, 259) -> root rows (B, T, 4); rows outside `mask` are 0.

        Time is padded to a multiple of `bucket`, the batch to a power of two (at most
        `batch_size`; larger batches go in chunks), so repeated calls reuse a few compiled shapes.
        """
        body = np.asarray(body, np.float32)
        b, t = body.shape[:2]
        mask = np.ones((b, t), bool) if mask is None else np.asarray(mask, bool)
        t_pad = bucket_length(max(t, 1), bucket)
        out = np.zeros((b, t, ROOT_DIM), np.float32)
        for start in range(0, b, batch_size):
            n = min(batch_size, b - start)
            rows = min(batch_size, 1 << (n - 1).bit_length())
            pb = np.zeros((rows, t_pad, BODY_DIM), np.float32)
            pm = np.zeros((rows, t_pad), bool)
            pb[:n, :t] = body[start : start + n]
            pm[:n, :t] = mask[start : start + n]
            out[start : start + n] = self.predict_root_padded(pb, pm)[:n, :t]
        return out


def recover_trajectory(
    tm: TrajectoryModel,
    features: np.ndarray,
    mask: np.ndarray | None = None,
    *,
    replace: Sequence[str] = ROOT_GROUPS,
    batch_size: int = 32,
    bucket: int = 64,
) -> np.ndarray:
    """Body features (B, T, 259) or full features (B, T, 263), unnormalised -> features (B, T, 263)
    with the predicted root features in [0:4] and the body [4:263] unchanged.

    `mask` (B, T) marks valid rows (all valid by default); root rows outside it are 0. With full
    features, `replace` may name a subset of the root groups (root_rot_velocity,
    root_linear_velocity, root_height) to predict; the others are kept from the input. Batched
    and bucketed (see `TrajectoryModel.predict_root`), so new lengths do not recompile.
    """
    x = np.asarray(features, np.float32)
    if x.ndim != 3 or x.shape[-1] not in (BODY_DIM, FEATURE_DIM):
        raise DataError(
            f"features: shape {x.shape}, expected (B, T, {BODY_DIM}) or (B, T, {FEATURE_DIM})"
        )
    if mask is not None and np.shape(mask) != x.shape[:2]:
        raise DataError(f"mask: shape {np.shape(mask)}, expected {x.shape[:2]}")
    body = x if x.shape[-1] == BODY_DIM else x[..., LAYOUT.body]
    sel = root_dims(replace)
    if not sel.all() and x.shape[-1] != FEATURE_DIM:
        raise DataError(
            f"replace={tuple(replace)} keeps some root features: "
            f"pass full (B, T, {FEATURE_DIM}) features"
        )
    root = tm.predict_root(body, mask, batch_size=batch_size, bucket=bucket)
    if not sel.all():
        valid = np.ones(x.shape[:2], bool) if mask is None else np.asarray(mask, bool)
        kept = np.where(valid[..., None], x[..., LAYOUT.root], 0.0)
        root = np.where(sel, root, kept)
    return np.concatenate([root, body], axis=-1).astype(np.float32)
