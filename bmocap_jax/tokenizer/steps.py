"""Pure training and evaluation steps of the tokenizer (jit them in the driver).

Randomness: the quantizer's key for step s is fold_in(stream_key(seed, 'quantizer'), s), so a
resumed run draws exactly what an uninterrupted one draws.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import optax

from bmocap_jax import rng
from bmocap_jax.configs.base import checked_compute_dtype
from bmocap_jax.configs.tokenizer import (
    LossConfig,
    ModelConfig,
    OptimConfig,
    QuantizerConfig,
)
from bmocap_jax.infra import loop, schedules
from bmocap_jax.infra.state import TrainState
from bmocap_jax.tokenizer.losses import source_weights, vq_loss
from bmocap_jax.tokenizer.model import VQVAE

Array = jax.Array


def build_model(model: ModelConfig, quantizer: QuantizerConfig) -> VQVAE:
    """The VQ-VAE of these configs; `model.compute_dtype` becomes the module's `dtype`."""
    fields = dataclasses.asdict(model)
    name = fields.pop("compute_dtype")
    dtype = jnp.dtype(checked_compute_dtype(name))
    return VQVAE(**fields, **dataclasses.asdict(quantizer), dtype=dtype)


def schedule_values(cfg: OptimConfig, total_steps: int) -> dict:
    """The learning-rate schedule's settings as arrays (infra.schedules.warmup_multistep_values):
    milestones are cfg.milestones plus cfg.milestone_fractions of `total_steps`."""
    milestones = schedules.resolve_milestones(cfg.milestones, cfg.milestone_fractions, total_steps)
    return schedules.warmup_multistep_values(cfg.lr, cfg.warmup_steps, milestones, cfg.gamma)


def learning_rate_schedule(cfg: OptimConfig, total_steps: int):
    """Linear warm-up to lr over `warmup_steps`, then x gamma at each milestone (MultiStepLR);
    milestones are cfg.milestones plus cfg.milestone_fractions of `total_steps`."""
    return schedule_from(schedule_values(cfg, total_steps))


def schedule_from(values: dict):
    """step -> learning rate for `schedule_values` (arrays, traced ones included)."""
    return partial(schedules.warmup_multistep_rate, **values)


def make_optimizer(
    cfg: OptimConfig, total_steps: int, schedule=None
) -> optax.GradientTransformation:
    """AdamW (torch defaults eps 1e-8) on the params only; the codebook is never optimised.
    `schedule` replaces cfg's learning-rate schedule (the same optimiser state either way)."""
    return optax.adamw(
        learning_rate_schedule(cfg, total_steps) if schedule is None else schedule,
        b1=cfg.b1, b2=cfg.b2, eps=1e-8, weight_decay=cfg.weight_decay,
    )


def init_state(
    model: VQVAE, tx: optax.GradientTransformation, seed: int, window: int
) -> TrainState:
    """Fresh state; the codebook is uninitialised until the first training batch. Built by one
    compiled program (op-by-op it leaves hundreds of MB of the host allocator's memory behind)
    with the seed's key as its argument, compiled ahead and, for a large state, dropped once the
    state exists (`loop.build_state`)."""
    return loop.build_state(_fresh_state, rng.stream_key(seed, "params"), model, tx, window)


@partial(jax.jit, static_argnums=(1, 2, 3))
def _fresh_state(key, model: VQVAE, tx: optax.GradientTransformation, window: int) -> TrainState:
    x = jnp.zeros((1, window, model.input_dim), jnp.float32)
    variables = model.init({"params": key}, x)
    return TrainState.create(variables["params"], tx, {"codebook": variables["codebook"]})


def train_step(
    state: TrainState,
    batch: dict,
    *,
    model: VQVAE,
    tx: optax.GradientTransformation,
    loss: LossConfig,
    seed,
    schedule=None,
) -> tuple[TrainState, dict]:
    """One optimisation step on batch {'features': (B, T, D) normalised, 'source': (B,)}.
    `seed`: an int, or its key (rng.root_key(seed), which may be traced)."""
    x = batch["features"]
    source = batch["source"]
    weights, latent_weights = source_weights(
        source, loss.weighting, loss.real_weight, loss.synthetic_weight
    )
    key = jax.random.fold_in(rng.stream_key(seed, "quantizer"), state.step)

    def loss_fn(params):
        (recon, aux), updates = model.apply(
            {"params": params, **state.collections}, x, train=True, step=state.step,
            window_weights=latent_weights, rngs={"quantizer": key}, mutable=["codebook"],
        )
        total, parts = vq_loss(recon, x, aux["commit_loss"], alpha=loss.alpha, beta=loss.beta,
                               kind=loss.reconstruction, window_weights=weights)
        return total, (parts, aux, updates)

    (_, (parts, aux, updates)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    new_state = state.apply_gradients(grads, tx, collections={**state.collections, **updates})
    per = parts.pop("recon_per_window")
    is_syn = (source == 1).astype(jnp.float32)
    metrics = {
        **parts,
        "perplexity": aux["perplexity"],
        "batch_codes_used": aux["batch_codes_used"],
        "utilization": aux["batch_codes_used"] / model.num_codes,
        "active_codes": aux["active_codes"],
        "dead_codes_reset": aux["dead_codes_reset"],
        "recon_loss_real": jnp.sum(per * (1 - is_syn)) / jnp.maximum(jnp.sum(1 - is_syn), 1.0),
        "recon_loss_synthetic": jnp.sum(per * is_syn) / jnp.maximum(jnp.sum(is_syn), 1.0),
        "synthetic_share": jnp.mean(is_syn),
        "lr": schedule(state.step) if schedule is not None else jnp.zeros((), jnp.float32),
        "grad_norm": optax.tree.norm(grads),
    }
    return new_state, metrics


@partial(jax.jit, static_argnames=("model",))
def reconstruct(variables: dict, x: Array, mask: Array | None, model: VQVAE) -> tuple[Array, Array]:
    """Eval-mode reconstruction (no codebook update): (recon (B, T, D), codes (B, T/4))."""
    (recon, aux) = model.apply(variables, x, mask, train=False)
    return recon, aux["codes"]


@partial(jax.jit, static_argnames=("model",))
def encode(variables: dict, x: Array, mask: Array | None, model: VQVAE) -> Array:
    return model.apply(variables, x, mask, method=VQVAE.encode)


@partial(jax.jit, static_argnames=("model",))
def decode(variables: dict, codes: Array, mask: Array | None, model: VQVAE) -> Array:
    return model.apply(variables, codes, mask, method=VQVAE.decode)
