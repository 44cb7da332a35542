"""The `Evaluator` inference wrapper: raw and normalised motion inputs, padding, chunking, texts."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from bmocap_jax.data import text_motion as tm
from bmocap_jax.data.humanml3d import Caption
from bmocap_jax.errors import DataError
from bmocap_jax.evaluation import evaluator as ev
from bmocap_jax.evaluation.inference import Evaluator

SIZES = dict(dim_word=8, dim_movement_enc_hidden=12, dim_movement_latent=10, dim_text_hidden=9,
             dim_motion_hidden=11, dim_coemb_hidden=7)
CAPTIONS = [Caption("a man walks forward", ("a/DET", "man/NOUN", "walk/VERB", "forward/ADV")),
            Caption("someone jumps up", ("someone/PRON", "jump/VERB", "up/ADV")),
            Caption("a person kicks", ("a/DET", "person/NOUN", "kick/VERB"))]


@pytest.fixture(scope="module")
def evaluator() -> Evaluator:
    model = ev.build_model(**SIZES)
    rng = np.random.default_rng(0)
    vocab = tm.build_vocabulary(CAPTIONS)
    return Evaluator(model=model, params=ev.init_params(model, jax.random.key(1)), vocab=vocab,
                     word_vectors=rng.normal(size=(len(vocab), 8)).astype(np.float32),
                     mean=rng.normal(size=263).astype(np.float32),
                     std=rng.uniform(0.5, 2.0, size=263).astype(np.float32), batch_size=4)


def _clips(rng, lengths):
    return [rng.normal(size=(n, 263)).astype(np.float32) for n in lengths]


def test_raw_and_normalized_inputs_agree_with_the_functional_core(evaluator):
    rng = np.random.default_rng(1)
    clips = _clips(rng, [40, 17, 196, 64, 8, 33])  # 6 clips: two chunks of 4, the last one padded
    raw = evaluator.embed_motions_raw(clips)
    normed = [(c - evaluator.mean) / evaluator.std for c in clips]
    np.testing.assert_allclose(evaluator.embed_motions_normalized(normed), raw, atol=1e-5)
    padded = np.stack([tm.normalize_pad(c, None, None, 196) for c in normed])
    lengths = np.array([c.shape[0] for c in clips], np.int32)
    core = np.asarray(ev.embed_motions(evaluator.params, padded, lengths, model=evaluator.model))
    np.testing.assert_allclose(raw, core, atol=1e-5)
    np.testing.assert_allclose(
        evaluator.embed_motion_batch_normalized(padded, lengths), core, atol=1e-5
    )
    # (N, T, D) with lengths is the same as the list of cut clips.
    stacked = np.stack([tm.normalize_pad(c, None, None, 196) for c in clips])
    np.testing.assert_allclose(evaluator.embed_motions_raw(stacked, lengths), raw, atol=1e-6)
    # Chunk size does not change the numbers.
    wide = dataclasses.replace(evaluator, batch_size=32)
    np.testing.assert_allclose(wide.embed_motions_raw(clips), raw, atol=1e-5)
    assert raw.shape == (6, SIZES["dim_coemb_hidden"])


def test_longer_clips_pad_to_a_multiple_of_four(evaluator):
    rng = np.random.default_rng(2)
    clips = _clips(rng, [201, 30])
    got = evaluator.embed_motions_normalized(clips)
    padded = np.stack([tm.normalize_pad(c, None, None, 204) for c in clips])
    want = np.asarray(
        ev.embed_motions(evaluator.params, padded, np.array([201, 30]), model=evaluator.model)
    )
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_input_errors(evaluator):
    no_stats = dataclasses.replace(evaluator, mean=None, std=None)
    clip = np.zeros((40, 263), np.float32)
    with pytest.raises(DataError, match="embed_motions_normalized"):
        no_stats.embed_motions_raw([clip])
    assert no_stats.embed_motions_normalized([clip]).shape == (1, SIZES["dim_coemb_hidden"])
    with pytest.raises(DataError, match=r"expected \(T, 263\)"):
        evaluator.embed_motions_raw([np.zeros((40, 262), np.float32)])
    with pytest.raises(DataError, match=r"\(N, T, D\)"):
        evaluator.embed_motions_raw(np.zeros((40, 263), np.float32))
    with pytest.raises(DataError, match="nothing to embed"):
        evaluator.embed_motions_normalized([])


def test_texts_and_fingerprint(evaluator):
    got = evaluator.embed_texts(CAPTIONS)
    word_ids, pos_ids, sent_len = tm.encode_captions(CAPTIONS, evaluator.vocab)
    wv, pos = tm.text_inputs(word_ids, pos_ids, evaluator.word_vectors)
    want = np.asarray(ev.embed_texts(evaluator.params, wv, pos, sent_len, model=evaluator.model))
    np.testing.assert_allclose(got, want, atol=1e-5)
    np.testing.assert_array_equal(evaluator.embed_text_ids(word_ids, pos_ids, sent_len), got)
    same = dataclasses.replace(evaluator)
    assert same.fingerprint == evaluator.fingerprint and len(evaluator.fingerprint) == 16
    changed = dataclasses.replace(
        evaluator, params=jax.tree.map(lambda a: a * 1.0, evaluator.params)
    )
    changed.params["text_encoder"]["pos_emb"]["bias"] = (
        changed.params["text_encoder"]["pos_emb"]["bias"] + 1.0
    )
    assert changed.fingerprint != evaluator.fingerprint
    assert dataclasses.replace(evaluator, mean=None, std=None).fingerprint != evaluator.fingerprint
