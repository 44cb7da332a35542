"""Pure training pieces of the text-to-motion transformer: optimiser, initial state, input
corruption, the per-sample loss, one train step, and the token-row resize for a new codebook.

The corruption key of step s is fold_in(stream_key(seed, 'corrupt'), s) and the dropout key
fold_in(stream_key(seed, 'dropout'), s), so a resumed run draws what an uninterrupted one draws.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax

from bmocap_jax import rng
from bmocap_jax.configs.base import checked_compute_dtype
from bmocap_jax.configs.generator import ModelConfig, OptimConfig
from bmocap_jax.generator import gpt
from bmocap_jax.infra import loop, schedules
from bmocap_jax.infra.state import TrainState

Array = jax.Array
TOKEN_ROW_RULES = ("keep", "reinit")


def gpt_config(cfg: ModelConfig) -> gpt.GPTConfig:
    """The transformer's sizes (the compute dtype is not one: see `build_model`)."""
    fields = dataclasses.asdict(cfg)
    fields.pop("compute_dtype")
    return gpt.GPTConfig(**fields)


def build_model(cfg: ModelConfig) -> gpt.Text2MotionTransformer:
    """The transformer of `cfg`, computing in `cfg.compute_dtype` (params stay float32)."""
    dtype = jnp.dtype(checked_compute_dtype(cfg.compute_dtype))
    return gpt.build_model(gpt_config(cfg), dtype)


def learning_rate_schedule(cfg: OptimConfig):
    """lr, then x gamma at each milestone (T2M-GPT's MultiStepLR; no warm-up)."""
    return schedules.warmup_multistep(cfg.lr, 0, cfg.milestones, cfg.gamma)


def make_optimizer(cfg: OptimConfig) -> optax.GradientTransformation:
    """AdamW on every parameter (T2M-GPT's decay option 'all'; torch's eps 1e-8)."""
    return optax.adamw(
        learning_rate_schedule(cfg), b1=cfg.b1, b2=cfg.b2, eps=1e-8, weight_decay=cfg.weight_decay
    )


def init_state(
    model: gpt.Text2MotionTransformer, tx: optax.GradientTransformation, seed: int
) -> TrainState:
    """Fresh state, built by one compiled program with the seed's key as its argument
    (`loop.build_state`; tokenizer.steps.init_state says why)."""
    return loop.build_state(_fresh_state, rng.stream_key(seed, "params"), model, tx)


@partial(jax.jit, static_argnums=(1, 2))
def _fresh_state(key, model: gpt.Text2MotionTransformer, tx: optax.GradientTransformation):
    return TrainState.create(gpt.init_params(model, key), tx)


def corrupt_inputs(tokens: Array, key: Array, pkeep: float, num_codes: int) -> Array:
    """Keep each input position with probability `pkeep` (END and PAD included), else put a
    uniform random code in [0, K) there; pkeep < 0 draws the keep rate per batch from U(0, 1)."""
    k_rate, k_keep, k_code = jax.random.split(key, 3)
    rate = jax.random.uniform(k_rate) if pkeep < 0 else pkeep
    keep = jax.random.bernoulli(k_keep, rate, tokens.shape)
    codes = jax.random.randint(k_code, tokens.shape, 0, num_codes, tokens.dtype)
    return jnp.where(keep, tokens, codes)


def sequence_loss(logits: Array, target: Array, lengths: Array) -> tuple[Array, dict]:
    """Mean over samples of each sample's mean cross-entropy over its tokens and END.

    logits (B, T, K + 1), target (B, T) with END at position `lengths` and PAD after it.
    """
    num_classes = logits.shape[-1]
    valid = jnp.arange(target.shape[1])[None, :] <= lengths[:, None]
    labels = jnp.minimum(target, num_classes - 1)  # PAD has no logit; it is masked out
    ce = optax.softmax_cross_entropy_with_integer_labels(logits, labels)
    count = jnp.maximum(valid.sum(1), 1)
    per_sample = jnp.sum(ce * valid, 1) / count
    hits = (jnp.argmax(logits, -1) == target) & valid
    return jnp.mean(per_sample), {"accuracy": jnp.sum(hits) / jnp.maximum(jnp.sum(valid), 1)}


def train_step(
    state: TrainState,
    batch: dict,
    *,
    model: gpt.Text2MotionTransformer,
    tx: optax.GradientTransformation,
    seed: int,
    pkeep: float,
    schedule=None,
) -> tuple[TrainState, dict]:
    """One step on {'text_feature': (B, clip_dim), 'tokens': (B, block), 'length': (B,)}."""
    tokens = batch["tokens"]
    inputs = tokens[:, :-1]
    if pkeep != 1.0:
        key = jax.random.fold_in(rng.stream_key(seed, "corrupt"), state.step)
        inputs = corrupt_inputs(inputs, key, pkeep, model.num_codes)
    dropout = jax.random.fold_in(rng.stream_key(seed, "dropout"), state.step)

    def loss_fn(params):
        logits = model.apply(
            {"params": params},
            batch["text_feature"],
            inputs,
            deterministic=False,
            rngs={"dropout": dropout},
        )
        return sequence_loss(logits, tokens, batch["length"])

    (loss, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    metrics = {
        "loss": loss,
        **parts,
        "grad_norm": optax.tree.norm(grads),
        "lr": schedule(state.step) if schedule is not None else jnp.zeros((), jnp.float32),
    }
    return state.apply_gradients(grads, tx), metrics


def eval_loss(params: dict, batch: dict, model: gpt.Text2MotionTransformer) -> tuple[Array, dict]:
    """The loss without corruption or dropout (validation)."""
    logits = model.apply({"params": params}, batch["text_feature"], batch["tokens"][:, :-1])
    return sequence_loss(logits, batch["tokens"], batch["length"])


def resize_token_rows(params: dict, num_codes: int, rule: str, key: Array) -> dict:
    """Params for a codebook of `num_codes` codes: the token embedding gets K + 2 rows and the
    head K + 1 outputs. END and PAD rows (and END's logit) move to K and K + 1; code rows are
    copied for codes 0..min(K_old, K) - 1 ('keep') or drawn afresh from N(0, 0.02) ('reinit'),
    as T2M-GPT initialises them. Every other parameter is unchanged."""
    if rule not in TOKEN_ROW_RULES:
        raise ValueError(f"token-row rule must be one of {TOKEN_ROW_RULES}, got {rule!r}")
    emb = np.asarray(params["trans_base"]["tok_emb"]["embedding"])
    head = np.asarray(params["trans_head"]["head"]["kernel"])
    old_k = emb.shape[0] - 2
    k_emb, k_head = jax.random.split(key)
    new_emb = np.array(0.02 * jax.random.normal(k_emb, (num_codes + 2, emb.shape[1])), emb.dtype)
    new_head = np.array(
        0.02 * jax.random.normal(k_head, (head.shape[0], num_codes + 1)), head.dtype
    )
    if rule == "keep":
        m = min(old_k, num_codes)
        new_emb[:m] = emb[:m]
        new_head[:, :m] = head[:, :m]
    new_emb[num_codes:] = emb[old_k:]  # END, PAD
    new_head[:, num_codes] = head[:, old_k]  # END's logit
    out = {half: dict(params[half]) for half in params}
    out["trans_base"]["tok_emb"] = {
        **params["trans_base"]["tok_emb"],
        "embedding": jnp.asarray(new_emb),
    }
    out["trans_head"]["head"] = {**params["trans_head"]["head"], "kernel": jnp.asarray(new_head)}
    return out
