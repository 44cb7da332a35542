"""The Flax evaluator against an independent numpy model, and evaluator training."""

from __future__ import annotations

import dataclasses
import json

import chex
import jax
import numpy as np
import pytest

from bmocap_jax.evaluation import evaluator as ev
from bmocap_jax.evaluation import metrics

SIZES = dict(dim_word=8, dim_movement_enc_hidden=12, dim_movement_latent=10, dim_text_hidden=9,
             dim_motion_hidden=11, dim_coemb_hidden=7)


def _sig(x):
    return 1.0 / (1.0 + np.exp(-x))


def _np_gru(p, x, h):
    """PyTorch GRU equations over a whole (T, in) sequence; returns the last state."""
    H = h.shape[-1]
    for xt in x:
        gi = xt @ p["w_ih"] + p["b_ih"]
        gh = h @ p["w_hh"] + p["b_hh"]
        r = _sig(gi[:H] + gh[:H])
        z = _sig(gi[H:2 * H] + gh[H:2 * H])
        n = np.tanh(gi[2 * H:] + r * gh[2 * H:])
        h = (1 - z) * n + z * h
    return h


def _np_bigru(p, x, length):
    seq = x[:length]
    return np.concatenate([_np_gru(p["forward"], seq, p["hidden"][0]), _np_gru(p["backward"], seq[::-1], p["hidden"][1])])


def _np_head(p, x):
    y = x @ p["linear_0"]["kernel"] + p["linear_0"]["bias"]
    y = (y - y.mean()) / np.sqrt(y.var() + 1e-5) * p["norm"]["scale"] + p["norm"]["bias"]
    y = np.where(y > 0, y, 0.2 * y)
    return y @ p["linear_1"]["kernel"] + p["linear_1"]["bias"]


def _np_conv(p, x):
    """Conv1d k4 s2 p1 on (T, C) with kernel (4, C, O)."""
    xp = np.pad(x, ((1, 1), (0, 0)))
    t_out = (x.shape[0] + 2 - 4) // 2 + 1
    return np.stack([np.einsum("kc,kco->o", xp[2 * t : 2 * t + 4], p["kernel"]) for t in range(t_out)]) + p["bias"]


def _np_motion(params, x, length):
    p = params["movement_encoder"]
    h = x[:, :259]
    for name in ("conv_0", "conv_1"):
        h = _np_conv(p[name], h)
        h = np.where(h > 0, h, 0.2 * h)
    mov = h @ p["out_net"]["kernel"] + p["out_net"]["bias"]
    q = params["motion_encoder"]
    emb = mov @ q["input_emb"]["kernel"] + q["input_emb"]["bias"]
    return _np_head(q["output_net"], _np_bigru(q["gru"], emb, length // 4))


def _np_text(params, wv, pos, length):
    q = params["text_encoder"]
    x = wv + pos @ q["pos_emb"]["kernel"] + q["pos_emb"]["bias"]
    emb = x @ q["input_emb"]["kernel"] + q["input_emb"]["bias"]
    return _np_head(q["output_net"], _np_bigru(q["gru"], emb, length))


@pytest.fixture(scope="module")
def tiny():
    model = ev.build_model(**SIZES)
    params = ev.init_params(model, jax.random.key(3))
    # Non-trivial LayerNorm parameters.
    params = jax.tree_util.tree_map_with_path(
        lambda path, v: v + 0.3 if "norm" in str(path) else v, params)
    return model, params


def test_motion_embedding_matches_numpy(tiny):
    model, params = tiny
    rng = np.random.default_rng(0)
    lengths = np.array([32, 12, 4, 27])
    x = rng.normal(size=(4, 32, 263)).astype(np.float32)
    got = np.asarray(ev.embed_motions(params, x, lengths, model=model))
    p = jax.tree.map(np.asarray, params)
    want = np.stack([_np_motion(p, x[i].astype(np.float64), int(n)) for i, n in enumerate(lengths)])
    np.testing.assert_allclose(got, want, atol=1e-4)


def test_text_embedding_matches_numpy_and_ignores_padding(tiny):
    model, params = tiny
    rng = np.random.default_rng(1)
    lengths = np.array([22, 3, 9])
    wv = rng.normal(size=(3, 22, 8)).astype(np.float32)
    pos = np.eye(15, dtype=np.float32)[rng.integers(0, 15, (3, 22))]
    got = np.asarray(ev.embed_texts(params, wv, pos, lengths, model=model))
    p = jax.tree.map(np.asarray, params)
    want = np.stack([_np_text(p, wv[i], pos[i], int(n)) for i, n in enumerate(lengths)])
    np.testing.assert_allclose(got, want, atol=1e-4)
    wv[1, 3:] = 50.0  # beyond sent_len
    np.testing.assert_allclose(np.asarray(ev.embed_texts(params, wv, pos, lengths, model=model)), got, atol=1e-6)


def test_lengths_do_not_retrace(tiny):
    model, params = tiny

    @jax.jit
    @chex.assert_max_traces(n=1)
    def embed(p, x, lens):
        return model.apply({"params": p}, x, lens, method=ev.TextMotionEvaluator.embed_motions)

    x = np.zeros((2, 24, 263), np.float32)
    for lens in ([24, 8], [4, 20], [12, 12]):
        embed(params, x, np.array(lens))


# -------------------------------------------------------------------------------------- training


def test_trained_evaluator_separates_held_out_pairs(trained_workdir, captioned_data):
    from bmocap_jax.data import humanml3d as layout
    from bmocap_jax.training.evaluator import load_evaluator

    evaluator = load_evaluator(trained_workdir)
    test = layout.load_split(captioned_data, "test", captions=True).clips
    motions = evaluator.embed_motions([c.features for c in test])
    texts = evaluator.embed_texts([c.captions[0] for c in test])
    rp = metrics.r_precision(texts, motions, 32, 3, key=jax.random.key(0))
    # 6 families in a batch of 32: perfect family recognition gives about 0.19 / 0.56; chance 1/32, 3/32.
    assert rp[0] > 3 / 32 and rp[2] > 0.3, rp
    matched = np.linalg.norm(texts - motions, axis=1).mean()
    mismatched = np.linalg.norm(texts - np.roll(motions, 1, axis=0), axis=1).mean()
    assert matched < 0.6 * mismatched
    meta = json.loads((trained_workdir / "evaluator" / "evaluator.json").read_text())
    assert meta["text"]["kind"] == "vocab" and meta["normalizer"] is True
    assert meta["provenance"]["stats"] == "computed from the training split"
    log = [json.loads(line) for line in (trained_workdir / "log.jsonl").read_text().splitlines()]
    match = [r["loss"] for r in log if r.get("stage") == "match"]
    assert match[-1] < match[0]
    # Root and foot-contact std are divided by feat_bias = 5 relative to the other dims' groups.
    assert evaluator.std[0] < evaluator.std[4]


def test_resume_gives_the_same_weights(tmp_path, captioned_data, tiny_config):
    from bmocap_jax.training.evaluator import load_evaluator, train_evaluator

    cfg = dataclasses.replace(tiny_config, movement_steps=3, steps=4, save_every=100, eval_every=100, log_every=1)
    straight = train_evaluator(captioned_data, tmp_path / "a", cfg, seed=1, progress=False)
    train_evaluator(captioned_data, tmp_path / "b", dataclasses.replace(cfg, steps=1), seed=1, progress=False)
    resumed = train_evaluator(captioned_data, tmp_path / "b", cfg, seed=1, progress=False)
    assert '"event": "resume", "step": 4' in (tmp_path / "b" / "log.jsonl").read_text()
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), straight.params, resumed.params)
    np.testing.assert_array_equal(straight.word_vectors, resumed.word_vectors)
    assert load_evaluator(tmp_path / "b").fingerprint == straight.fingerprint
    with pytest.raises(Exception, match="movement_steps"):
        train_evaluator(captioned_data, tmp_path / "b", dataclasses.replace(cfg, movement_steps=5), seed=1, progress=False)
