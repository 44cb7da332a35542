"""Generator training pieces against closed forms and a numpy reference."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax.configs import generator as gc
from bmocap_jax.generator import gpt, steps

TINY = gc.ModelConfig(num_codes=16, embed_dim=32, clip_dim=8, block_size=9, num_layers=1, n_head=2)


def _batch(seed: int, b: int = 4, cfg: gc.ModelConfig = TINY) -> dict:
    r = np.random.default_rng(seed)
    lengths = r.integers(1, cfg.block_size - 1, b)
    tokens = np.full((b, cfg.block_size), cfg.num_codes + 1, np.int32)
    for i, n in enumerate(lengths):
        tokens[i, :n] = r.integers(0, cfg.num_codes, n)
        tokens[i, n] = cfg.num_codes  # END
    return {
        "text_feature": r.normal(size=(b, cfg.clip_dim)).astype(np.float32),
        "tokens": tokens,
        "length": lengths.astype(np.int32),
    }


def test_sequence_loss_matches_numpy():
    r = np.random.default_rng(0)
    batch = _batch(1)
    logits = r.normal(size=(4, TINY.block_size, TINY.num_codes + 1)).astype(np.float32)
    loss, parts = steps.sequence_loss(
        jnp.asarray(logits), jnp.asarray(batch["tokens"]), jnp.asarray(batch["length"])
    )
    logp = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    per, hits, count = [], 0, 0
    for i, n in enumerate(batch["length"]):
        t = batch["tokens"][i, : n + 1]  # the tokens and END; PAD never counts
        per.append(-np.mean(logp[i, np.arange(n + 1), t]))
        hits += int((logits[i, : n + 1].argmax(-1) == t).sum())
        count += n + 1
    np.testing.assert_allclose(float(loss), np.mean(per), rtol=1e-5)  # mean of per-sample means
    assert float(parts["accuracy"]) == pytest.approx(hits / count)


def test_corruption_keeps_the_asked_share_and_never_writes_end_or_pad():
    tokens = jnp.full((100, 100), 16, jnp.int32)  # all END: any code < 16 is a replacement
    key = jax.random.key(3)
    np.testing.assert_array_equal(steps.corrupt_inputs(tokens, key, 1.0, 16), tokens)
    none = np.asarray(steps.corrupt_inputs(tokens, key, 0.0, 16))
    assert none.max() < 16 and none.min() >= 0
    half = np.asarray(steps.corrupt_inputs(tokens, key, 0.5, 16))
    assert abs((half == 16).mean() - 0.5) < 0.02
    np.testing.assert_array_equal(half, np.asarray(steps.corrupt_inputs(tokens, key, 0.5, 16)))
    rates = [
        float((np.asarray(steps.corrupt_inputs(tokens, jax.random.key(s), -1.0, 16)) == 16).mean())
        for s in range(6)
    ]
    assert np.std(rates) > 0.05  # pkeep -1: a keep rate drawn per batch


def test_schedule_is_multistep_without_warmup():
    sched = steps.learning_rate_schedule(gc.OptimConfig(lr=1e-4, milestones=(10, 20), gamma=0.05))
    assert [float(sched(s)) for s in (0, 9, 10, 19, 20)] == pytest.approx(
        [1e-4, 1e-4, 5e-6, 5e-6, 2.5e-7]
    )


def test_paper_size_matches_t2mgpt():
    # T2M-GPT's README model: 228,415,488 parameters, of which the unused learned position table
    # and the fixed sinusoid (51 x 1024 each) have no counterpart here.
    model = steps.build_model(gc.PAPER.model)
    n = sum(x.size for x in jax.tree.leaves(gpt.param_shapes(model)))
    assert n == 228_415_488 - 2 * 51 * 1024


def test_train_step_learns_deterministically_and_resumes_by_step():
    model, optim = steps.build_model(TINY), gc.OptimConfig(lr=3e-3, milestones=())
    tx = steps.make_optimizer(optim)
    fn = jax.jit(lambda s, b: steps.train_step(s, b, model=model, tx=tx, seed=5, pkeep=0.5))
    batch = {k: jnp.asarray(v) for k, v in _batch(2, b=8).items()}
    state = steps.init_state(model, tx, seed=5)
    losses, states = [], []
    for _ in range(30):
        state, m = fn(state, batch)
        losses.append(float(m["loss"]))
        states.append(state)
    assert losses[-1] < 0.7 * losses[0]
    again = steps.init_state(model, tx, seed=5)
    for _ in range(30):
        again, _ = fn(again, batch)
    chex.assert_trees_all_equal(state.params, again.params)
    # a state restored at step 10 continues exactly (keys come from the step, not a counter)
    resumed = jax.tree.map(jnp.array, states[9])
    for _ in range(20):
        resumed, _ = fn(resumed, batch)
    chex.assert_trees_all_equal(resumed.params, state.params)


@pytest.mark.parametrize("rule", ["keep", "reinit"])
def test_resize_moves_end_and_pad_and_touches_nothing_else(rule):
    model = steps.build_model(TINY)
    params = gpt.init_params(model, jax.random.key(0))
    out = steps.resize_token_rows(params, 40, rule, jax.random.key(1))
    emb, head = params["trans_base"]["tok_emb"]["embedding"], params["trans_head"]["head"]["kernel"]
    new_emb, new_head = (
        out["trans_base"]["tok_emb"]["embedding"],
        out["trans_head"]["head"]["kernel"],
    )
    assert new_emb.shape == (42, 32) and new_head.shape == (32, 41)
    np.testing.assert_array_equal(new_emb[40:], emb[16:])  # END, PAD
    np.testing.assert_array_equal(new_head[:, 40], head[:, 16])  # END's logit
    if rule == "keep":
        np.testing.assert_array_equal(new_emb[:16], emb[:16])
        np.testing.assert_array_equal(new_head[:, :16], head[:, :16])
    else:
        assert not np.allclose(new_emb[:16], emb[:16])
    assert 0.015 < float(np.std(np.asarray(new_emb[16:40]))) < 0.025  # fresh rows ~ N(0, 0.02)
    rest = lambda p: {k: v for k, v in p["trans_base"].items() if k != "tok_emb"}  # noqa: E731
    chex.assert_trees_all_equal(rest(out), rest(params))
    resized = steps.build_model(gc.ModelConfig(**{**TINY.__dict__, "num_codes": 40}))
    logits = gpt.logits(out, jnp.zeros((1, 8)), jnp.array([[39, 40]]), resized)  # code 39, END
    assert logits.shape == (1, 3, 41)
    with pytest.raises(ValueError, match="token-row rule"):
        steps.resize_token_rows(params, 40, "guess", jax.random.key(1))
