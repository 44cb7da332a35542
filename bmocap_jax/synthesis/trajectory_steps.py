"""Pure training pieces of the trajectory model: optimiser, initial state, one train step.

The dropout key of step s is fold_in(stream_key(seed, 'dropout'), s), so a resumed run draws
what an uninterrupted one draws.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import optax

from bmocap_jax import rng
from bmocap_jax.configs.trajectory import LossConfig, ModelConfig, OptimConfig
from bmocap_jax.errors import ConfigError
from bmocap_jax.features.humanml3d import LAYOUT
from bmocap_jax.features.normalization import Normalizer
from bmocap_jax.infra import loop
from bmocap_jax.infra.state import TrainState
from bmocap_jax.synthesis import trajectory as traj


def check_model_config(cfg: ModelConfig) -> None:
    if cfg.width % cfg.heads:
        raise ConfigError(f"model.width {cfg.width} is not divisible by model.heads {cfg.heads}")
    unknown = sorted(set(cfg.dropped_inputs) - set(traj.BODY_GROUPS))
    if unknown:
        raise ConfigError(
            f"model.dropped_inputs: unknown groups {unknown}; "
            f"groups are {', '.join(traj.BODY_GROUPS)}"
        )


def learning_rate_schedule(cfg: OptimConfig, total_steps: int):
    """Linear warm-up to lr over `warmup_steps`, then cosine decay to lr x final_lr_fraction."""

    def schedule(step):
        step = jnp.asarray(step, jnp.float32)
        warm = jnp.minimum((step + 1.0) / max(cfg.warmup_steps, 1), 1.0)
        span = max(total_steps - cfg.warmup_steps, 1)
        frac = jnp.clip((step - cfg.warmup_steps) / span, 0.0, 1.0)
        cosine = cfg.final_lr_fraction + (1 - cfg.final_lr_fraction) * 0.5 * (
            1 + jnp.cos(jnp.pi * frac)
        )
        return cfg.lr * warm * cosine

    return schedule


def make_optimizer(cfg: OptimConfig, total_steps: int) -> optax.GradientTransformation:
    adamw = optax.adamw(learning_rate_schedule(cfg, total_steps), b1=cfg.b1, b2=cfg.b2, eps=1e-8,
                        weight_decay=cfg.weight_decay)
    return (
        optax.chain(optax.clip_by_global_norm(cfg.clip_norm), adamw) if cfg.clip_norm > 0 else adamw
    )


def init_state(
    model: traj.TrajectoryTransformer, tx: optax.GradientTransformation, seed: int, window: int
) -> TrainState:
    """Fresh state, built by one compiled program with the seed's key as its argument
    (`loop.build_state`; tokenizer.steps.init_state says why)."""
    return loop.build_state(_fresh_state, rng.stream_key(seed, "params"), model, tx, window)


@partial(jax.jit, static_argnums=(1, 2, 3))
def _fresh_state(key, model: traj.TrajectoryTransformer, tx: optax.GradientTransformation,
                 window: int) -> TrainState:
    x = jnp.zeros((1, window, traj.BODY_DIM), jnp.float32)
    return TrainState.create(model.init({"params": key}, x)["params"], tx)


def train_step(
    state: TrainState,
    batch: dict,
    normalizer: Normalizer,
    *,
    model: traj.TrajectoryTransformer,
    tx: optax.GradientTransformation,
    loss: LossConfig,
    seed: int,
    relative_velocity: bool = True,
    dropped: tuple[str, ...] = (),
    schedule=None,
) -> tuple[TrainState, dict]:
    """One step on {'features': (B, T, 263) unnormalised, 'mask': (B, T) bool}."""
    feats, mask = batch["features"], batch["mask"]
    x = traj.model_inputs(feats[..., LAYOUT.body], normalizer, relative_velocity, dropped)
    target = feats[..., LAYOUT.root]
    key = jax.random.fold_in(rng.stream_key(seed, "dropout"), state.step)
    weights = jnp.array(
        [loss.yaw_weight, loss.velocity_weight, loss.velocity_weight, loss.height_weight]
    )

    def loss_fn(params):
        pred = model.apply({"params": params}, x, mask, train=True, rngs={"dropout": key})
        return traj.root_loss(pred, target, mask, normalizer, kind=loss.kind, beta=loss.beta,
                              dim_weights=weights, trajectory_weight=loss.trajectory_weight)

    (total, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    new_state = state.apply_gradients(grads, tx)
    metrics = {"loss": total, **parts, "grad_norm": optax.tree.norm(grads),
               "lr": schedule(state.step) if schedule is not None else jnp.zeros((), jnp.float32)}
    return new_state, metrics
