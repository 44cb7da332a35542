"""The evaluator's pure training pieces: the contrastive loss, the state and the two steps."""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax.configs.evaluator import EvaluatorModelConfig, EvaluatorTrainConfig
from bmocap_jax.evaluation import training

MODEL = EvaluatorModelConfig(dim_word=8, dim_movement_enc_hidden=12, dim_movement_latent=12,
                             dim_text_hidden=10, dim_motion_hidden=10, dim_coemb_hidden=6)
CFG = EvaluatorTrainConfig(model=MODEL, text="vocab", lr=1e-2, movement_lr=1e-2)
SETTINGS = training.StepSettings.from_config(CFG)
VOCAB = 11


def _np_contrastive(t, m, shift, margin):
    d = lambda a, b: np.sqrt(((a - b + 1e-6) ** 2).sum(-1))  # noqa: E731
    mis = m[(np.arange(len(m)) + shift) % len(m)]
    return np.mean(d(t, m) ** 2) + np.mean(np.maximum(margin - d(t, mis), 0.0) ** 2)


def test_contrastive_loss_matches_numpy():
    rng = np.random.default_rng(0)
    t, m = rng.normal(size=(5, 6)).astype(np.float32), rng.normal(size=(5, 6)).astype(np.float32)
    for shift in (1, 3):
        loss, logs = training.contrastive_loss(
            jnp.asarray(t), jnp.asarray(m), jnp.int32(shift), 3.0
        )
        np.testing.assert_allclose(float(loss), _np_contrastive(t, m, shift, 3.0), rtol=1e-5)
        assert float(logs["loss_pos"]) + float(logs["loss_neg"]) == pytest.approx(
            float(loss), rel=1e-6
        )
    # Mismatched pairs farther apart than the margin cost nothing.
    far = (np.arange(5)[:, None] * 100.0 * np.eye(6)[0]).astype(np.float32)  # rows 100 apart
    _, logs = training.contrastive_loss(jnp.asarray(far), jnp.asarray(far), jnp.int32(1), 10.0)
    assert float(logs["loss_neg"]) == 0.0 and float(logs["loss_pos"]) < 1e-6


def test_settings_ignore_step_counts_and_bookkeeping():
    other = dataclasses.replace(
        CFG, steps=3, movement_steps=5, log_every=1, batch_size=4, glove_dir="x"
    )
    assert training.StepSettings.from_config(other) == SETTINGS
    assert hash(training.StepSettings.from_config(other)) == hash(SETTINGS)
    assert training.StepSettings.from_config(dataclasses.replace(CFG, margin=2.0)) != SETTINGS


def test_init_state_learned_and_fixed_word_vectors():
    key = jax.random.key(0)
    learned = training.init_state(SETTINGS, key, VOCAB)
    assert learned.params["word_embedding"].shape == (VOCAB, MODEL.dim_word)
    assert set(learned.opt_state) == {"movement", "text", "motion"} and int(learned.step) == 0
    fixed = training.init_state(SETTINGS, key, None)
    assert "word_embedding" not in fixed.params
    jax.tree.map(
        np.testing.assert_array_equal, fixed.params["evaluator"], learned.params["evaluator"]
    )
    again = training.init_state(SETTINGS, key, VOCAB)
    jax.tree.map(np.testing.assert_array_equal, again.params, learned.params)


def _match_batch(rng, b=4, t=16, length=8):
    return {
        "word_ids": rng.integers(0, VOCAB, size=(b, length)).astype(np.int32),
        "pos_ids": rng.integers(0, 15, size=(b, length)).astype(np.int32),
        "sent_len": np.full(b, length, np.int32),
        "motion": rng.normal(size=(b, t, MODEL.dim_pose)).astype(np.float32),
        "length": np.full(b, t, np.int32),
        "shift": np.int32(1),
    }


def test_movement_step_trains_only_the_movement_networks():
    state = training.init_state(SETTINGS, jax.random.key(1), VOCAB)
    step = jax.jit(partial(training.movement_step, settings=SETTINGS, seed=0))
    batch = {
        "windows": np.random.default_rng(0).normal(size=(4, 8, MODEL.dim_pose)).astype(np.float32)
    }
    new, logs = step(state, batch)
    assert int(new.step) == 1 and set(logs) == {"loss", "loss_rec", "loss_sparsity", "loss_smooth"}
    moved = jax.tree.map(
        lambda a, b: bool(np.any(np.asarray(a) != np.asarray(b))), new.params, state.params
    )
    assert all(jax.tree.leaves(moved["evaluator"]["movement_encoder"])) and all(
        jax.tree.leaves(moved["decoder"])
    )
    assert not any(jax.tree.leaves(moved["evaluator"]["text_encoder"]))
    assert not any(jax.tree.leaves(moved["word_embedding"]))
    # Dropout is keyed by (seed, step): the same state and seed repeat exactly, another seed
    # differs.
    again, again_logs = step(state, batch)
    jax.tree.map(np.testing.assert_array_equal, again.params, new.params)
    assert float(again_logs["loss"]) == float(logs["loss"])
    _, other_logs = jax.jit(partial(training.movement_step, settings=SETTINGS, seed=1))(
        state, batch
    )
    assert float(other_logs["loss"]) != float(logs["loss"])


def test_match_step_freezes_the_movement_encoder_and_lowers_the_loss():
    state = training.init_state(SETTINGS, jax.random.key(2), VOCAB)
    step = jax.jit(partial(training.match_step, settings=SETTINGS))
    forward = partial(training.match_forward, settings=SETTINGS)
    batch = _match_batch(np.random.default_rng(3))
    _, (_, text_emb, motion_emb) = jax.eval_shape(forward, state.params, batch, None)
    assert text_emb.shape == motion_emb.shape == (4, MODEL.dim_coemb_hidden)
    new, first = step(state, batch, None)  # logs hold the loss before the update
    for _ in range(9):
        new, logs = step(new, batch, None)
    assert (
        int(new.step) == 10
        and float(logs["grad_norm_text"]) > 0
        and float(logs["grad_norm_motion"]) > 0
    )
    assert float(logs["loss"]) < float(first["loss"])
    jax.tree.map(
        np.testing.assert_array_equal,
        new.params["evaluator"]["movement_encoder"],
        state.params["evaluator"]["movement_encoder"],
    )
    jax.tree.map(np.testing.assert_array_equal, new.params["decoder"], state.params["decoder"])
    assert np.any(
        np.asarray(new.params["word_embedding"]) != np.asarray(state.params["word_embedding"])
    )
    # Fixed (GloVe) word vectors: no word_embedding param is needed or made (traced, not compiled).
    fixed = training.init_state(SETTINGS, jax.random.key(2), None)
    glove = jnp.asarray(np.random.default_rng(4).normal(size=(VOCAB, MODEL.dim_word)), jnp.float32)
    out, _ = jax.eval_shape(step, fixed, batch, glove)
    assert "word_embedding" not in out.params
