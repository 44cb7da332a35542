"""CLIP's text tower in Flax (a tiny one against a numpy forward) and the offline hashed encoder."""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax.errors import DataError
from bmocap_jax.generator import text

CFG = text.TINY  # vocab 100, context 16, width 64, 2 layers, 2 heads, mlp 256, embed 32
SOT, EOT = 1, CFG.vocab_size - 1


def toy_tokenizer(texts):
    """chars -> ids 2..91; [SOT] + ids + [EOT], truncated keeping EOT, zero-padded."""
    out = np.zeros((len(texts), CFG.context_length), np.int32)
    for i, t in enumerate(texts):
        row = [SOT] + [2 + ord(ch) % 90 for ch in t] + [EOT]
        if len(row) > CFG.context_length:
            row = row[: CFG.context_length - 1] + [EOT]
        out[i, : len(row)] = row
    return out


@pytest.fixture(scope="module")
def params():
    """Random params with every leaf perturbed (LayerNorm scales and biases included)."""
    p = text.init_params(CFG, jax.random.key(0))
    leaves, tree = jax.tree.flatten(p)
    keys = jax.random.split(jax.random.key(1), len(leaves))
    noisy = [x + 0.1 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)]
    return jax.tree.unflatten(tree, noisy)


def _ln(x, p):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + 1e-5) * p["scale"] + p["bias"]


def numpy_forward(p, tokens):
    """OpenAI CLIP's encode_text, written out in float64 numpy."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), p)
    b, t = tokens.shape
    w, h = CFG.width, CFG.heads
    d = w // h
    x = p["token_embedding"]["embedding"][tokens] + p["positional_embedding"][:t]
    mask = np.triu(np.full((t, t), -np.inf), 1)
    for i in range(CFG.layers):
        blk = p[f"resblocks_{i}"]
        y = _ln(x, blk["ln_1"])
        qkv = y @ blk["attn"]["in_proj"]["kernel"] + blk["attn"]["in_proj"]["bias"]
        q, k, v = (qkv[..., j * w : (j + 1) * w].reshape(b, t, h, d) for j in range(3))
        att = np.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(d) + mask
        att = np.exp(att - att.max(-1, keepdims=True))
        att /= att.sum(-1, keepdims=True)
        y = np.einsum("bhqk,bkhd->bqhd", att, v).reshape(b, t, w)
        x = x + y @ blk["attn"]["out_proj"]["kernel"] + blk["attn"]["out_proj"]["bias"]
        y = _ln(x, blk["ln_2"])
        y = y @ blk["mlp"]["c_fc"]["kernel"] + blk["mlp"]["c_fc"]["bias"]
        y = y / (1 + np.exp(-1.702 * y))  # QuickGELU
        x = x + y @ blk["mlp"]["c_proj"]["kernel"] + blk["mlp"]["c_proj"]["bias"]
    x = _ln(x, p["ln_final"])
    return x[np.arange(b), tokens.argmax(-1)] @ p["text_projection"]


CAPTIONS = ["a man walks", "jump", "", "someone waves both hands high above", "kick left", "x y"]


def test_tower_matches_numpy_forward(params):
    tokens = toy_tokenizer(CAPTIONS)
    got = np.asarray(text.encode_tokens(params, jnp.asarray(tokens), CFG))
    want = numpy_forward(params, tokens)
    assert got.shape == (len(CAPTIONS), CFG.embed_dim) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=2e-5, rtol=1e-5)


def test_param_shapes_follow_config():
    p = text.init_params(CFG, jax.random.key(0))
    assert p["token_embedding"]["embedding"].shape == (100, 64)
    assert p["positional_embedding"].shape == (16, 64)
    assert p["resblocks_1"]["attn"]["in_proj"]["kernel"].shape == (64, 192)
    assert p["resblocks_0"]["mlp"]["c_fc"]["kernel"].shape == (64, 256)
    assert p["text_projection"].shape == (64, 32)
    assert "resblocks_2" not in p
    with pytest.raises(ValueError, match="divisible"):
        text.CLIPTextConfig(width=64, heads=3).validate()


def test_causal_mask_tokens_after_eot_do_not_matter(params):
    tokens = toy_tokenizer(["a man walks"])  # EOT at position 12
    eot = int(tokens[0].argmax())
    after, before = tokens.copy(), tokens.copy()
    after[0, eot + 1 :] = np.arange(eot + 1, CFG.context_length) % 50 + 2  # < EOT: argmax kept
    before[0, 2] = 77
    enc = lambda t: np.asarray(text.encode_tokens(params, jnp.asarray(t), CFG))
    base = enc(tokens)
    assert np.abs(enc(after) - base).max() < 1e-6
    assert np.abs(enc(before) - base).max() > 1e-3  # the check itself sees a change


def test_batches_give_bitwise_identical_rows(params):
    enc = text.TextEncoder(params, CFG, toy_tokenizer, batch_size=4)
    caps = [f"caption number {i} " + "w" * i for i in range(10)]
    together = enc.encode(caps)
    one_by_one = np.concatenate([enc.encode([c]) for c in caps])
    reversed_rows = enc.encode(caps[::-1])[::-1]
    np.testing.assert_array_equal(together, one_by_one)
    np.testing.assert_array_equal(together, reversed_rows)
    assert together.shape == (10, CFG.embed_dim) and together.dtype == np.float32
    assert enc.encode([]).shape == (0, CFG.embed_dim)
    with pytest.raises(TypeError):
        enc.encode("one caption")


def test_batches_reuse_one_compiled_program(params):
    enc = text.TextEncoder(params, CFG, toy_tokenizer, batch_size=3)
    enc.encode(["warm up"])
    before = text.encode_tokens._cache_size()
    for n in (1, 2, 4, 7):
        enc.encode(["walk"] * n)
    assert text.encode_tokens._cache_size() == before


# --------------------------------------------------------------------------------------------
# The hashed encoder


def documented_vector(item: str, dim: int) -> np.ndarray:
    raw = hashlib.shake_256(item.encode("utf-8")).digest(4 * dim)
    u = (np.frombuffer(raw, "<u4").astype(np.float64) + 0.5) / 2.0**31 - 1.0
    return u / np.linalg.norm(u)


def documented_caption(caption: str, dim: int = 512) -> np.ndarray:
    words = re.findall(r"[a-z0-9]+", caption.lower())
    v = np.mean([documented_vector("w:" + w, dim) for w in words], 0)
    if len(words) > 1:
        pairs = [documented_vector(f"b:{a} {b}", dim) for a, b in zip(words, words[1:])]
        v = v + 0.5 * np.mean(pairs, 0)
    return v / np.linalg.norm(v)


def test_hashed_encoder_follows_the_documented_rule():
    enc = text.HashedTextEncoder()
    caps = ["A person walks forward, then turns.", "jump", "the 2 men wave"]
    got = enc.encode(caps)
    want = np.stack([documented_caption(c) for c in caps])
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert got.dtype == np.float32 and got.shape == (3, 512)
    assert enc.kind == "hashed" and enc.name == "hashed-512" and len(enc.fingerprint) == 64
    # pinned values: a change of the rule must be deliberate (and change the fingerprint)
    np.testing.assert_allclose(got[1, :3], [-0.01335695, 0.01990798, -0.01231302], atol=1e-6)


def test_hashed_encoder_is_the_same_in_another_process():
    code = (
        "import json; from bmocap_jax.generator.text import HashedTextEncoder; "
        "print(json.dumps(HashedTextEncoder().encode(['a man walks then sits']).tolist()))"
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    there = np.asarray(json.loads(out.stdout.strip().splitlines()[-1]), np.float32)
    here = text.HashedTextEncoder().encode(["a man walks then sits"])
    np.testing.assert_array_equal(there, here)


def test_hashed_encoder_distinguishes_word_order_and_is_unit_norm():
    enc = text.HashedTextEncoder()
    a, b, c, d = enc.encode(
        [
            "a man walks then jumps",
            "a man jumps then walks",
            "A MAN walks, then jumps!",
            "kick",
        ]
    )
    assert float(a @ b) < 0.95  # same words, other order
    assert float(a @ b) > float(a @ d)  # but closer than a caption sharing no word
    np.testing.assert_array_equal(a, c)  # case and punctuation do not count
    norms = np.linalg.norm(np.stack([a, b, c, d]), axis=1)
    np.testing.assert_allclose(norms, 1.0, atol=1e-6)
    small = text.HashedTextEncoder(dim=16)
    assert small.encode(["walk"]).shape == (1, 16) and small.fingerprint != enc.fingerprint


def test_hashed_encoder_names_a_bad_caption():
    enc = text.HashedTextEncoder()
    with pytest.raises(DataError, match="caption 1: .* no words"):
        enc.encode(["walk", " ,.! "])
    with pytest.raises(DataError, match="caption 2: expected a str"):
        enc.encode(["walk", "run", None])
