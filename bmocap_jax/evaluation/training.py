"""Losses and train steps of the text-motion evaluator, pure and jit-able: the movement
auto-encoder stage and the contrastive co-embedding stage, on one `infra.state.TrainState`.
The recipe: docs/evaluation.md ("Training an evaluator"); the driver: `stages.evaluator`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from bmocap_jax import rng as rngs
from bmocap_jax.configs.evaluator import EvaluatorModelConfig, EvaluatorTrainConfig
from bmocap_jax.evaluation import evaluator as ev
from bmocap_jax.infra.state import TrainState

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class StepSettings:
    """The config fields the steps depend on (runs that differ only in step counts, logging or
    data share one compilation)."""

    model: EvaluatorModelConfig
    movement_dropout: float
    movement_lr: float
    lambda_sparsity: float
    lambda_smooth: float
    lr: float
    grad_clip: float
    margin: float

    @classmethod
    def from_config(cls, cfg: EvaluatorTrainConfig) -> StepSettings:
        return cls(cfg.model, cfg.movement_dropout, cfg.movement_lr, cfg.lambda_sparsity,
                   cfg.lambda_smooth, cfg.lr, cfg.grad_clip, cfg.margin)


def movement_optimizer(settings: StepSettings) -> optax.GradientTransformation:
    return optax.adam(settings.movement_lr)


def encoder_optimizer(settings: StepSettings) -> optax.GradientTransformation:
    """For the text and the motion encoder, each clipped separately as the reference does."""
    return optax.chain(optax.clip_by_global_norm(settings.grad_clip), optax.adam(settings.lr))


def _movement_networks(
    settings: StepSettings,
) -> tuple[ev.MovementConvEncoder, ev.MovementConvDecoder]:
    m = settings.model
    encoder = ev.MovementConvEncoder(
        m.dim_movement_enc_hidden, m.dim_movement_latent, settings.movement_dropout
    )
    return encoder, ev.MovementConvDecoder(m.dim_movement_enc_hidden, m.dim_pose)


def _movement_params(params: dict) -> dict:
    return {
        "movement_encoder": params["evaluator"]["movement_encoder"],
        "decoder": params["decoder"],
    }


def _split_match_params(params: dict) -> tuple[dict, dict]:
    text = {"text_encoder": params["evaluator"]["text_encoder"]}
    if "word_embedding" in params:
        text["word_embedding"] = params["word_embedding"]
    return text, {"motion_encoder": params["evaluator"]["motion_encoder"]}


def _merge_match_params(params: dict, text: dict, motion: dict) -> dict:
    evaluator = dict(
        params["evaluator"],
        text_encoder=text["text_encoder"],
        motion_encoder=motion["motion_encoder"],
    )
    out = dict(params, evaluator=evaluator)
    if "word_embedding" in text:
        out["word_embedding"] = text["word_embedding"]
    return out


def init_state(settings: StepSettings, key: Array, vocab_size: int | None) -> TrainState:
    """Fresh state: params {'evaluator', 'decoder'[, 'word_embedding']} and the optimiser states
    {'movement', 'text', 'motion'}; vocab_size None means fixed (GloVe) word vectors, else a
    learned (vocab_size, dim_word) table."""
    k1, k2, k3 = jax.random.split(key, 3)
    m = settings.model
    _, decoder = _movement_networks(settings)
    params = {"evaluator": ev.init_params(ev.model_from_config(m), k1)}
    params["decoder"] = ev.torch_like_init(decoder, k2, jnp.zeros((1, 4, m.dim_movement_latent)))
    if vocab_size is not None:
        seed = [int(v) for v in np.asarray(jax.random.key_data(k3)).ravel()]
        params["word_embedding"] = jnp.asarray(
            np.random.default_rng(seed).standard_normal((vocab_size, m.dim_word)), jnp.float32
        )
    text, motion = _split_match_params(params)
    tx = encoder_optimizer(settings)
    opt_state = {
        "movement": movement_optimizer(settings).init(_movement_params(params)),
        "text": tx.init(text),
        "motion": tx.init(motion),
    }
    return TrainState(
        step=jnp.zeros((), jnp.int32), params=params, opt_state=opt_state, collections={}
    )


# --------------------------------------------------------------------------------------------
# Stage 1: movement auto-encoder


def movement_loss(
    movement: dict, x: Array, key: Array, settings: StepSettings
) -> tuple[Array, dict]:
    """L1 reconstruction + lambda_sparsity mean|z| + lambda_smooth L1(z[t+1] - z[t]), dropout on."""
    encoder, decoder = _movement_networks(settings)
    z = encoder.apply(
        {"params": movement["movement_encoder"]},
        x[..., : settings.model.dim_pose - 4],
        deterministic=False,
        rngs={"dropout": key},
    )
    recon = decoder.apply({"params": movement["decoder"]}, z)
    rec = jnp.mean(jnp.abs(recon - x))
    sparsity = jnp.mean(jnp.abs(z))
    smooth = jnp.mean(jnp.abs(z[:, 1:] - z[:, :-1]))
    loss = rec + settings.lambda_sparsity * sparsity + settings.lambda_smooth * smooth
    return loss, {"loss_rec": rec, "loss_sparsity": sparsity, "loss_smooth": smooth}


def movement_step(state: TrainState, batch: dict, *, settings: StepSettings, seed: int):
    """One Adam step on {'windows': (B, window, D) normalised}; dropout keyed by (seed, step)."""
    key = rngs.stream_key(seed, "dropout", state.step)
    p = state.params
    movement = _movement_params(p)
    grad_fn = jax.value_and_grad(movement_loss, has_aux=True)
    (loss, logs), grads = grad_fn(movement, batch["windows"], key, settings)
    updates, opt = movement_optimizer(settings).update(grads, state.opt_state["movement"], movement)
    movement = optax.apply_updates(movement, updates)
    evaluator = dict(p["evaluator"], movement_encoder=movement["movement_encoder"])
    params = dict(p, evaluator=evaluator, decoder=movement["decoder"])
    new = state.replace(
        step=state.step + 1, params=params, opt_state=dict(state.opt_state, movement=opt)
    )
    return new, dict(logs, loss=loss)


# --------------------------------------------------------------------------------------------
# Stage 2: co-embedding


def contrastive_loss(
    text_emb: Array, motion_emb: Array, shift: Array, margin: float
) -> tuple[Array, dict]:
    """Matched pairs d^2; mismatched (motions rolled by `shift`) max(0, margin - d)^2; batch
    means."""

    def dist(a, b):
        return jnp.linalg.norm(a - b + 1e-6, axis=-1)  # as torch pairwise_distance (eps 1e-6)

    pos = jnp.mean(dist(text_emb, motion_emb) ** 2)
    mis = jnp.roll(motion_emb, -shift, axis=0)  # row i pairs with motion (i + shift) % B
    neg = jnp.mean(jnp.maximum(margin - dist(text_emb, mis), 0.0) ** 2)
    return pos + neg, {"loss_pos": pos, "loss_neg": neg}


def match_forward(params: dict, batch: dict, glove: Array | None, *, settings: StepSettings):
    """Contrastive loss of a protocol batch {'word_ids', 'pos_ids', 'sent_len', 'motion',
    'length', 'shift'} -> (loss, (logs, text_emb, motion_emb)); the movement encoder is frozen.
    `glove`: fixed word vectors, or None for the learned params['word_embedding']."""
    model = ev.model_from_config(settings.model)
    table = params["word_embedding"] if glove is None else glove
    word_vecs = table[batch["word_ids"]]
    pos = jax.nn.one_hot(batch["pos_ids"], model.dim_pos_ohot)
    variables = {"params": params["evaluator"]}
    movements = jax.lax.stop_gradient(
        model.apply(variables, batch["motion"], method=ev.TextMotionEvaluator.movements)
    )
    motion_emb = model.apply(
        variables, movements, batch["length"], method=ev.TextMotionEvaluator.embed_movements
    )
    text_emb = model.apply(
        variables, word_vecs, pos, batch["sent_len"], method=ev.TextMotionEvaluator.embed_texts
    )
    loss, logs = contrastive_loss(text_emb, motion_emb, batch["shift"], settings.margin)
    return loss, (logs, text_emb, motion_emb)


def match_step(state: TrainState, batch: dict, glove: Array | None, *, settings: StepSettings):
    """One step of the text encoder (+ word embedding) and the motion encoder, each with its own
    clipped Adam."""
    text, motion = _split_match_params(state.params)

    def loss_fn(text, motion):
        return match_forward(
            _merge_match_params(state.params, text, motion), batch, glove, settings=settings
        )

    grad_fn = jax.value_and_grad(loss_fn, argnums=(0, 1), has_aux=True)
    (loss, (logs, _, _)), (g_text, g_motion) = grad_fn(text, motion)
    tx = encoder_optimizer(settings)
    u_text, o_text = tx.update(g_text, state.opt_state["text"], text)
    u_motion, o_motion = tx.update(g_motion, state.opt_state["motion"], motion)
    params = _merge_match_params(
        state.params, optax.apply_updates(text, u_text), optax.apply_updates(motion, u_motion)
    )
    opt_state = dict(state.opt_state, text=o_text, motion=o_motion)
    logs = dict(
        logs,
        loss=loss,
        grad_norm_text=optax.tree.norm(g_text),
        grad_norm_motion=optax.tree.norm(g_motion),
    )
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state), logs
