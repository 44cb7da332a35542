"""The Flax evaluator networks against an independent numpy model."""

from __future__ import annotations

import chex
import jax
import numpy as np
import pytest

from bmocap_jax.configs.evaluator import EvaluatorModelConfig
from bmocap_jax.evaluation import evaluator as ev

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
    return np.concatenate(
        [
            _np_gru(p["forward"], seq, p["hidden"][0]),
            _np_gru(p["backward"], seq[::-1], p["hidden"][1]),
        ]
    )


def _np_head(p, x):
    y = x @ p["linear_0"]["kernel"] + p["linear_0"]["bias"]
    y = (y - y.mean()) / np.sqrt(y.var() + 1e-5) * p["norm"]["scale"] + p["norm"]["bias"]
    y = np.where(y > 0, y, 0.2 * y)
    return y @ p["linear_1"]["kernel"] + p["linear_1"]["bias"]


def _np_conv(p, x):
    """Conv1d k4 s2 p1 on (T, C) with kernel (4, C, O)."""
    xp = np.pad(x, ((1, 1), (0, 0)))
    t_out = (x.shape[0] + 2 - 4) // 2 + 1
    return (
        np.stack([np.einsum("kc,kco->o", xp[2 * t : 2 * t + 4], p["kernel"]) for t in range(t_out)])
        + p["bias"]
    )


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
        lambda path, v: v + 0.3 if "norm" in str(path) else v, params
    )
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
    np.testing.assert_allclose(
        np.asarray(ev.embed_texts(params, wv, pos, lengths, model=model)), got, atol=1e-6
    )


def test_lengths_do_not_retrace(tiny):
    model, params = tiny

    @jax.jit
    @chex.assert_max_traces(n=1)
    def embed(p, x, lens):
        return model.apply({"params": p}, x, lens, method=ev.TextMotionEvaluator.embed_motions)

    x = np.zeros((2, 24, 263), np.float32)
    for lens in ([24, 8], [4, 20], [12, 12]):
        embed(params, x, np.array(lens))


def test_model_from_config_builds_the_sizes():
    cfg = EvaluatorModelConfig(**SIZES)
    model = ev.model_from_config(cfg)
    assert model == ev.build_model(**SIZES)
    shapes = ev.param_shapes(model)
    assert shapes["text_encoder"]["pos_emb"]["kernel"].shape == (15, SIZES["dim_word"])
    assert shapes["motion_encoder"]["gru"]["hidden"].shape == (2, SIZES["dim_motion_hidden"])
    assert ev.model_from_config(EvaluatorModelConfig()) == ev.OFFICIAL
