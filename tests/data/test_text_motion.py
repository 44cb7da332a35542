"""Caption tokens -> evaluator inputs, GloVe files, and the evaluation items and source."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import text_motion as tm
from bmocap_jax.data.humanml3d import Caption, Clip
from bmocap_jax.errors import DataError

VOCAB = tm.Vocabulary(
    (
        "sos",
        "eos",
        "unk",
        "a",
        "man",
        "kick",
        "with",
        "his",
        "left",
        "leg",
        "or",
        "someone",
        "something",
        "stand",
        "person",
        "walk",
        "slowly",
    )
)


def test_pos_classes_in_official_order():
    assert tm.POS_CLASSES[:9] == ("VERB", "NOUN", "DET", "ADP", "NUM", "AUX", "PRON", "ADJ", "ADV")
    assert tm.POS_CLASSES[9:] == ("Loc_VIP", "Body_VIP", "Obj_VIP", "Act_VIP", "Desc_VIP", "OTHER")
    assert len(tm.POS_CLASSES) == 15


def test_real_caption_tokens(humanml3d_samples):
    caption = layout.read_captions(humanml3d_samples / "texts" / "000000.txt")[0]
    word_ids, pos_ids, sent_len = tm.encode_tokens(tm.caption_tokens(caption), VOCAB)
    # a/DET man/NOUN kick/VERB something/PRON or/CCONJ someone/PRON with/ADP his/DET left/ADJ
    # leg/NOUN
    assert sent_len == 12 and word_ids.shape == (22,)
    words = [VOCAB.words[i] for i in word_ids[:sent_len]]
    assert words == [
        "sos",
        "a",
        "man",
        "kick",
        "something",
        "or",
        "someone",
        "with",
        "his",
        "left",
        "leg",
        "eos",
    ]
    pos = [tm.POS_CLASSES[i] for i in pos_ids[:sent_len]]
    # kick -> Act_VIP, left -> Loc_VIP, leg -> Body_VIP override spaCy; CCONJ is not a class:
    # OTHER.
    assert pos == [
        "OTHER",
        "DET",
        "NOUN",
        "Act_VIP",
        "PRON",
        "OTHER",
        "PRON",
        "ADP",
        "DET",
        "Loc_VIP",
        "Body_VIP",
        "OTHER",
    ]
    assert all(VOCAB.words[i] == "unk" for i in word_ids[sent_len:])
    assert all(p == tm.OTHER for p in pos_ids[sent_len:])


def test_unknown_words_and_cropping():
    tokens = ["dance/VERB"] + ["man/NOUN"] * 30
    word_ids, pos_ids, sent_len = tm.encode_tokens(tokens, VOCAB)
    assert sent_len == 22 and len(word_ids) == 22  # 20 words + sos + eos
    assert (
        VOCAB.words[word_ids[1]] == "unk" and pos_ids[1] == tm.OTHER
    )  # unknown: unk/OTHER, even though VIP
    assert VOCAB.words[word_ids[-1]] == "eos"
    # Exactly 20 tokens: not cropped; 21 tokens: cropped to 20.
    assert tm.encode_tokens(["man/NOUN"] * 20, VOCAB)[2] == 22
    assert tm.encode_tokens(["man/NOUN"] * 21, VOCAB)[2] == 22
    assert tm.encode_tokens([], VOCAB)[2] == 2


def test_text_inputs_and_fallback_tokens():
    vectors = np.arange(len(VOCAB) * 3, dtype=np.float32).reshape(len(VOCAB), 3)
    word_ids, pos_ids, _ = tm.encode_captions([Caption("A man walks, slowly!")], VOCAB)
    wv, oh = tm.text_inputs(word_ids, pos_ids, vectors)
    assert wv.shape == (1, 22, 3) and oh.shape == (1, 22, 15)
    np.testing.assert_array_equal(wv[0, 2], vectors[VOCAB.id("man")])
    assert (
        oh.sum() == 22 and oh[0, 4, tm.POS_INDEX["Desc_VIP"]] == 1
    )  # "slowly" from the fallback tokens
    assert VOCAB.words[word_ids[0, 3]] == "unk"  # "walks" is not lemmatised by the fallback


def test_build_vocabulary():
    v = tm.build_vocabulary(
        [Caption("x", ("b/NOUN", "a/DET", "b/NOUN")), Caption("y", ("c/VERB",))], min_count=1
    )
    assert v.words == ("sos", "eos", "unk", "a", "b", "c")
    assert tm.build_vocabulary(
        [Caption("x", ("b/NOUN", "a/DET", "b/NOUN"))], min_count=2
    ).words == ("sos", "eos", "unk", "b")


def test_glove_loader(tmp_path):
    with pytest.raises(DataError, match="missing our_vab_data.npy"):
        tm.load_glove(tmp_path)
    words = ["sos", "eos", "unk", "walk"]
    vectors = np.arange(12, dtype=np.float32).reshape(4, 3)
    np.save(tmp_path / "our_vab_data.npy", vectors)
    (tmp_path / "our_vab_words.pkl").write_bytes(pickle.dumps(words))
    (tmp_path / "our_vab_idx.pkl").write_bytes(
        pickle.dumps({"sos": 3, "eos": 2, "unk": 1, "walk": 0})
    )
    vocab, table = tm.load_glove(tmp_path)
    assert vocab.words == tuple(words)
    np.testing.assert_array_equal(table, vectors[[3, 2, 1, 0]])
    # Pickles that would import anything are refused.
    (tmp_path / "our_vab_words.pkl").write_bytes(pickle.dumps(np.float32(1.0)))
    with pytest.raises(DataError, match="unreadable"):
        tm.load_glove(tmp_path)


def _clip(cid, n, captions):
    return Clip(cid, features=np.zeros((n, 263), np.float32), captions=tuple(captions))


def test_eval_items_follow_the_protocol():
    whole = Caption("a man walks", ("walk/VERB",))
    clips = [
        _clip("short", 39, [whole]),
        _clip("long", 200, [whole]),
        _clip(
            "ok",
            150,
            [
                whole,
                Caption("jumps", (), 1.0, 4.0),
                Caption("tiny", (), 1.0, 2.5),
                Caption("beyond", (), 5.0, 9.0),
            ],
        ),
        _clip("tagsonly", 120, [Caption("sits", (), 0.5, 3.0)]),
    ]
    items = tm.build_eval_items(clips)
    names = [it.name for it in items]
    assert names == ["ok", "ok@1", "ok@3", "tagsonly@0"]
    assert (items[1].start, items[1].stop) == (20, 80)
    assert (items[2].start, items[2].stop) == (100, 150)  # cut at the clip's end (50 frames)
    assert items[0].captions == (whole,)


def test_crop_rules():
    assert tm.round_length(117, 0.5) == 116 and tm.round_length(117, 0.2) == 112
    assert tm.crop_window(117, 0.5, 0.0) == (0, 116)
    assert tm.crop_window(117, 0.5, 0.999999) == (1, 116)
    assert tm.crop_window(117, 0.1, 0.999999) == (5, 112)


def _source(seed=0, repeat=0, **kw):
    rng = np.random.default_rng(5)
    feats = {
        f"{i:03d}": rng.normal(size=(int(rng.integers(40, 200)), 263)).astype(np.float32)
        for i in range(40)
    }
    caps = [Caption(f"cap {k}", ("a/DET", "man/NOUN")[: k + 1]) for k in range(3)]
    items = tm.build_eval_items(
        [Clip(cid, features=f, captions=tuple(caps)) for cid, f in feats.items()]
    )
    mean = np.full(263, 0.5, np.float32)
    std = np.full(263, 2.0, np.float32)
    return tm.TextMotionEvalSource(
        items, feats, VOCAB, mean, std, seed=seed, repeat=repeat, **kw
    ), feats


def test_source_is_deterministic_and_follows_the_rules():
    src, feats = _source()
    a, b = src[7], _source()[0][7]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    import grain

    via_grain = grain.MapDataset.source(src)[7]  # a grain random-access source as it is
    np.testing.assert_array_equal(via_grain["motion"], a["motion"])
    other = _source(repeat=1)[0]
    assert any(not np.array_equal(src[i]["motion"], other[i]["motion"]) for i in range(10))
    lengths, floors = [], 0
    for i in range(len(src)):
        e = src[i]
        n = feats[src.items[i].clip_id].shape[0]
        m, off = int(e["length"]), int(e["offset"])
        assert m % 4 == 0 and m in (n // 4 * 4, (n // 4 - 1) * 4) and 0 <= off <= n - m
        floors += m == n // 4 * 4
        x = feats[src.items[i].clip_id][off : off + m]
        np.testing.assert_allclose(e["motion"][:m], (x - 0.5) / 2.0, rtol=1e-6)
        assert not e["motion"][m:].any() and e["motion"].shape == (196, 263)
        lengths.append(m)
    # Over many draws, about 2/3 of the lengths are the floor.
    coins = [src.draws(i)[1] for i in range(len(src))] + [
        tm.TextMotionEvalSource(src.items, feats, VOCAB, None, None, seed=s).draws(0)[1]
        for s in range(3000)
    ]
    assert np.mean(np.array(coins) >= 1 / 3) == pytest.approx(2 / 3, abs=0.03)


def test_source_predictions_match_the_ground_truth_window():
    src, feats = _source()
    shifted = {k: v + 1.0 for k, v in feats.items()}
    short = {k: v[:-8] for k, v in feats.items()}
    p = tm.TextMotionEvalSource(
        src.items, feats, VOCAB, src.mean, src.std, 0, 0, pred_features=shifted
    )
    for i in range(5):
        e = p[i]
        m = int(e["length"])
        assert int(e["pred_length"]) == m
        np.testing.assert_allclose(e["pred_motion"][:m], e["motion"][:m] + 0.5, atol=1e-5)
    q = tm.TextMotionEvalSource(
        src.items, feats, VOCAB, src.mean, src.std, 0, 0, pred_features=short
    )
    for i in range(len(q)):
        e = q[i]
        n = feats[q.items[i].clip_id].shape[0] - 8
        assert int(e["pred_length"]) <= n
    full = tm.TextMotionEvalSource(
        src.items, feats, VOCAB, src.mean, src.std, 0, 0, pred_features=short, pred_window="full"
    )
    e = full[0]
    assert int(e["pred_length"]) == min(short[full.items[0].clip_id].shape[0], 196)


def test_load_predictions_reports_missing(tmp_path):
    items = [tm.EvalItem("a", "a", 0, 50, ()), tm.EvalItem("b@1", "b", 0, 50, ())]
    layout.write_clip(tmp_path, "a", features=np.zeros((50, 263), np.float32))
    with pytest.raises(DataError, match="1 clips have no prediction .*b"):
        tm.load_predictions(tmp_path, items)
    layout.write_clip(tmp_path, "b@1", features=np.ones((48, 263), np.float32))
    out = tm.load_predictions(tmp_path, items, "full")
    assert sorted(out) == ["a", "b@1"]
