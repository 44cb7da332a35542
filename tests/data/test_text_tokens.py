"""The text-token folder reader, T2M-GPT's item rules, the sample layout (drop, END, PAD) and the
grain pipeline, on hand-written token folders (no tokenizer needed)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bmocap_jax import fileio
from bmocap_jax.data import text_tokens as tt
from bmocap_jax.errors import DataError

K = 16  # num_codes of the hand-written folders
END, PAD = K, K + 1


def cap(text: str, start: float = 0.0, end: float = 0.0) -> dict:
    return {"text": text, "tokens": [], "start": start, "end": end}


def write_folder(folder: Path, clips: dict[str, tuple[np.ndarray, list[dict]]],
                 num_codes: int = K, unit: int = 4, tokenizer_hash: str = "a" * 64) -> Path:
    """A token folder as `bmocap tokenize` writes it (only the fields the reader needs)."""
    entries = []
    for clip_id, (codes, captions) in clips.items():
        fileio.save_npy(folder / f"{clip_id}.npy", np.asarray(codes, np.int32))
        entries.append({"id": clip_id, "num_tokens": int(len(codes)), "offset": 0,
                        "frames": int(len(codes)) * unit, "captions": captions})
    fileio.write_json(folder / tt.INDEX_FILE, {
        "format": tt.FORMAT, "version": tt.VERSION, "tokenizer_hash": tokenizer_hash,
        "num_codes": num_codes, "downsampling": unit, "split": "train", "seed": 0,
        "clips": entries,
    })
    return folder


def codes(n: int, start: int = 0) -> np.ndarray:
    return ((np.arange(n) + start) % K).astype(np.int32)


@pytest.fixture
def folder(tmp_path) -> Path:
    return write_folder(tmp_path, {
        "a": (codes(30), [cap("a walks"), cap("a strolls"), cap("a waves", 1.3, 4.1),
                          cap("a past the end", 9.0, 9.5), cap("a too short", 1.0, 1.1)]),
        "b": (codes(12, 3), [cap("b jumps", 0.5, 2.0)]),
        "c": (codes(10, 5), []),
        "d": (codes(10, 7), [cap("d only empty", 0.1, 0.15)]),
    })


def edit_index(folder: Path, **changes) -> None:
    path = folder / tt.INDEX_FILE
    index = json.loads(path.read_text())
    index.update(changes)
    path.write_text(json.dumps(index))


# --------------------------------------------------------------------------------------------
# Reading and checking a folder


def test_read_token_index_loads_codes(folder):
    index = tt.read_token_index(folder)
    assert [c["id"] for c in index["clips"]] == ["a", "b", "c", "d"]
    np.testing.assert_array_equal(index["clips"][1]["codes"], codes(12, 3))
    assert index["clips"][1]["codes"].dtype == np.int32
    assert index["num_codes"] == K and index["folder"] == str(folder)


def test_read_token_index_errors(tmp_path, folder):
    with pytest.raises(DataError, match="no token index"):
        tt.read_token_index(tmp_path / "nowhere")
    edit_index(folder, format="something-else")
    with pytest.raises(DataError, match="not a bmocap-text-tokens index"):
        tt.read_token_index(folder)
    edit_index(folder, format=tt.FORMAT, version=tt.VERSION + 1)
    with pytest.raises(DataError, match="version"):
        tt.read_token_index(folder)
    edit_index(folder, version=tt.VERSION, num_codes="16")
    with pytest.raises(DataError, match="num_codes"):
        tt.read_token_index(folder)
    edit_index(folder, num_codes=K)
    tt.read_token_index(folder)  # repaired
    (folder / tt.INDEX_FILE).write_text("{not json")
    with pytest.raises(DataError, match="unreadable"):
        tt.read_token_index(folder)


@pytest.mark.parametrize(
    "bad, message",
    [
        (None, "b.npy: token file of clip 'b'.*is missing"),
        (codes(12, 3).astype(np.int64), r"b.npy: codes int64 \(12,\).*expects int32 \(12,\)"),
        (codes(11, 3), r"b.npy: codes int32 \(11,\).*expects int32 \(12,\)"),
        (codes(12, 3).reshape(3, 4), r"codes int32 \(3, 4\)"),
        (np.r_[codes(11), K].astype(np.int32), r"b.npy: codes must lie in \[0, 16\).*\[0, 16\]"),
        (np.r_[codes(11), -1].astype(np.int32), r"\[0, 16\).*got \[-1, "),
    ],
)
def test_bad_clip_files_are_refused(folder, bad, message):
    path = folder / "b.npy"
    if bad is None:
        path.unlink()
    else:
        np.save(path, bad)
    with pytest.raises(DataError, match=message):
        tt.read_token_index(folder)


def test_check_tokenizer(folder):
    index = tt.read_token_index(folder)
    tt.check_tokenizer(index, "a" * 64, K)  # the right one passes
    tt.check_tokenizer(index, None, K)  # no hash: only K is checked
    with pytest.raises(DataError, match=r"made by tokenizer aaaaaaaaaaaa, not by this one "
                                        r"\(bbbbbbbbbbbb\)"):
        tt.check_tokenizer(index, "b" * 64, K)
    with pytest.raises(DataError, match="K = 16 codes, expected K = 32"):
        tt.check_tokenizer(index, "a" * 64, 32)


def test_tokenizer_fingerprint_sees_config_and_codebook():
    model, quant = {"num_codes": 4, "width": 8}, {"mu": 0.99}
    book = np.arange(12, dtype=np.float32).reshape(4, 3)
    h = tt.tokenizer_fingerprint(model, quant, book)
    assert h == tt.tokenizer_fingerprint(dict(reversed(model.items())), quant, book.copy())
    other = book.copy()
    other[2, 1] += 1e-6
    assert tt.tokenizer_fingerprint(model, quant, other) != h
    assert tt.tokenizer_fingerprint({**model, "width": 9}, quant, book) != h
    assert tt.tokenizer_fingerprint(model, {"mu": 0.9}, book) != h
    assert tt.tokenizer_fingerprint(model, quant, book.reshape(3, 4)) != h  # shape counts


# --------------------------------------------------------------------------------------------
# Items


def test_items_follow_t2m_gpt_rules(folder):
    items, report = tt.build_items_report(tt.read_token_index(folder))
    by_name = {it.name: it for it in items}
    assert sorted(by_name) == ["a", "a@2", "b@0"]
    whole = by_name["a"]
    assert whole.captions == ("a walks", "a strolls") and (whole.start, whole.stop) == (0, 30)
    np.testing.assert_array_equal(whole.tokens, codes(30))
    # by hand: int(1.3 * 20 / 4) = int(6.5) = 6, int(4.1 * 20 / 4) = int(20.5) = 20
    timed = by_name["a@2"]
    assert (timed.start, timed.stop, timed.captions) == (6, 20, ("a waves",))
    np.testing.assert_array_equal(timed.tokens, codes(30)[6:20])
    # b: only a timed caption -> no whole-clip item; int(0.5 * 5) = 2, int(2.0 * 5) = 10
    assert (by_name["b@0"].start, by_name["b@0"].stop) == (2, 10)
    np.testing.assert_array_equal(by_name["b@0"].tokens, codes(12, 3)[2:10])
    # a@3 starts past the clip's 30 tokens (45:47), a@4 is 5:5, d@0 is 0:0: all empty
    assert report == {"items": 3, "whole_clip_items": 1, "timed_items": 2,
                      "empty_timed_slices": 3, "clips_without_caption": 2,
                      "skipped_ids": ["c", "d"]}
    again = tt.build_items(tt.read_token_index(folder))
    assert [(it.name, it.start, it.stop, it.captions) for it in again] == [
        (it.name, it.start, it.stop, it.captions) for it in items
    ]
    assert tt.count_truncated(items, block_size=15) == 1  # a (30 tokens); a@2 has 14
    assert tt.count_truncated(items, block_size=31) == 0


def test_timed_slice_uses_the_index_unit(tmp_path):
    write_folder(tmp_path, {"x": (codes(40), [cap("x", 2.0, 7.9)])}, unit=8)
    (item,) = tt.build_items(tt.read_token_index(tmp_path))
    assert (item.start, item.stop) == (int(2.0 * 20 / 8), int(7.9 * 20 / 8)) == (5, 19)


# --------------------------------------------------------------------------------------------
# One sample


class ScriptedRng:
    """Stands in for np.random.Generator: `integers` returns the scripted values in order."""

    def __init__(self, *values):
        self.values = list(values)

    def integers(self, high):
        value = self.values.pop(0)
        assert 0 <= value < high
        return value


def sample(tokens, *draws, block_size=8, feats=None):
    feats = np.eye(2, 3, dtype=np.float32) if feats is None else feats
    element = {"tokens": np.asarray(tokens, np.int32), "text_features": feats}
    return tt.SampleTextTokens(block_size, K)(element, ScriptedRng(*draws))


def test_sample_layout_and_drop_rule():
    # draws: caption row, coin (2 of 0..2 = drop), coin2 (0 = T2M-GPT's True = drop the LAST)
    keep = sample([3, 4, 5, 6, 7], 1, 0, 0)
    np.testing.assert_array_equal(keep["tokens"], [3, 4, 5, 6, 7, END, PAD, PAD])
    assert keep["length"] == 5 and keep["length"].dtype == np.int32
    assert keep["tokens"].dtype == np.int32 and keep["tokens"].shape == (8,)
    np.testing.assert_array_equal(keep["text_feature"], [0, 1, 0])  # caption row 1
    assert keep["text_feature"].dtype == np.float32
    tail = sample([3, 4, 5, 6, 7], 0, 2, 0)
    np.testing.assert_array_equal(tail["tokens"], [3, 4, 5, 6, END, PAD, PAD, PAD])
    head = sample([3, 4, 5, 6, 7], 0, 2, 1)
    np.testing.assert_array_equal(head["tokens"], [4, 5, 6, 7, END, PAD, PAD, PAD])
    assert tail["length"] == head["length"] == 4
    one = sample([9], 0, 2, 0)  # a single token is never dropped (T2M-GPT would empty it)
    np.testing.assert_array_equal(one["tokens"], [9, END] + [PAD] * 6)
    assert one["length"] == 1


def test_long_sequences_are_cut_to_block_size_minus_one():
    full = sample(np.arange(10), 0, 0, 0, block_size=6)
    np.testing.assert_array_equal(full["tokens"], [0, 1, 2, 3, 4, END])  # no PAD left
    assert full["length"] == 5
    head = sample(np.arange(10), 0, 2, 1, block_size=6)  # drop first, then cut
    np.testing.assert_array_equal(head["tokens"], [1, 2, 3, 4, 5, END])
    exact = sample(np.arange(6), 0, 2, 0, block_size=6)  # drop last: 5 tokens fit exactly
    np.testing.assert_array_equal(exact["tokens"], [0, 1, 2, 3, 4, END])


# --------------------------------------------------------------------------------------------
# The pipeline


def features_for(items, dim=4) -> dict[str, np.ndarray]:
    texts = sorted({c for it in items for c in it.captions})
    return {t: np.full((dim,), i, np.float32) for i, t in enumerate(texts)}


def take(ds, n):
    it = iter(ds.to_iter_dataset())
    return [next(it) for _ in range(n)]


def test_batches_format(folder):
    items = tt.build_items(tt.read_token_index(folder))
    feats = features_for(items)
    ds = tt.text_token_batches(items, feats, batch_size=5, block_size=40, num_codes=K, seed=0)
    by_caption = {tuple(v): k for k, v in feats.items()}
    owners = {c: it for it in items for c in it.captions}
    for batch in take(ds, 4):
        assert set(batch) == {"text_feature", "tokens", "length"}
        assert batch["text_feature"].shape == (5, 4) and batch["text_feature"].dtype == np.float32
        assert batch["tokens"].shape == (5, 40) and batch["tokens"].dtype == np.int32
        assert batch["length"].shape == (5,) and batch["length"].dtype == np.int32
        for f, row, n in zip(batch["text_feature"], batch["tokens"], batch["length"]):
            item = owners[by_caption[tuple(f)]]  # the feature is one of the item's captions'
            assert n in (item.num_tokens, item.num_tokens - 1)
            assert row[n] == END and (row[n + 1:] == PAD).all() and (row[:n] < K).all()
            source = item.tokens.tolist()
            assert row[:n].tolist() in (source, source[:-1], source[1:])


def test_drop_frequency_head_tail_and_caption_choice(tmp_path):
    write_folder(tmp_path, {"x": (codes(10), [cap("first"), cap("second")])})
    items = tt.build_items(tt.read_token_index(tmp_path))
    feats = {"first": np.zeros(2, np.float32), "second": np.ones(2, np.float32)}
    ds = tt.text_token_batches(items, feats, batch_size=100, block_size=51, num_codes=K, seed=3)
    batches = take(ds, 30)
    lengths = np.concatenate([b["length"] for b in batches])
    tokens = np.concatenate([b["tokens"] for b in batches])
    second = np.concatenate([b["text_feature"][:, 0] for b in batches])
    dropped = lengths == 9
    assert set(np.unique(lengths)) == {9, 10}
    assert abs(dropped.mean() - 1 / 3) < 0.04  # 3000 draws: ~4.6 standard deviations
    head = dropped & (tokens[:, 0] == 1)  # the first token (0) dropped
    tail = dropped & (tokens[:, 8] == 8)  # the last token (9) dropped
    assert (head ^ tail)[dropped].all()
    assert abs(head.sum() / dropped.sum() - 0.5) < 0.07
    assert abs(second.mean() - 0.5) < 0.05


def test_batches_are_reproducible_and_resume(folder):
    items = tt.build_items(tt.read_token_index(folder))
    feats = features_for(items)

    def build(seed=0):
        return tt.text_token_batches(items, feats, batch_size=4, block_size=40, num_codes=K,
                                     seed=seed)

    first, again = take(build(), 6), take(build(), 6)
    for a, b in zip(first, again):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    ds = build()
    for k in (0, 5):  # random access (what each grain worker does) gives batch k too
        np.testing.assert_array_equal(ds[k]["tokens"], first[k]["tokens"])
    other = take(build(seed=1), 6)
    assert any((a["tokens"] != b["tokens"]).any() for a, b in zip(first, other))
    it = iter(ds.to_iter_dataset())
    for _ in range(3):
        next(it)
    state = it.get_state()
    expected = [next(it) for _ in range(3)]
    it2 = iter(build().to_iter_dataset())
    it2.set_state(state)
    for e in expected:
        got = next(it2)
        for key in e:
            np.testing.assert_array_equal(got[key], e[key])
    np.testing.assert_array_equal(expected[0]["tokens"], first[3]["tokens"])


class OnlyGetitem:
    def __init__(self, table):
        self.table = table

    def __getitem__(self, text):
        return self.table[text]


def test_missing_text_features_fail_up_front(folder):
    from bmocap_jax.stages.text_features import TextFeatures

    items = tt.build_items(tt.read_token_index(folder))
    feats = features_for(items)
    del feats["a waves"]
    with pytest.raises(DataError, match=r"1 of 4 captions have no text feature: 'a waves'"):
        tt.text_token_batches(items, feats, batch_size=2, num_codes=K, seed=0)
    with pytest.raises(DataError, match="'a waves'"):
        tt.text_token_batches(items, OnlyGetitem(feats), batch_size=2, num_codes=K, seed=0)
    texts = list(feats)
    cache = TextFeatures({t: i for i, t in enumerate(texts)}, np.stack([feats[t] for t in texts]))
    with pytest.raises(DataError, match="'a waves'"):
        tt.text_token_batches(items, cache, batch_size=2, num_codes=K, seed=0)
    full = features_for(items)
    texts = list(full)
    cache = TextFeatures({t: i for i, t in enumerate(texts)}, np.stack([full[t] for t in texts]))
    via_cache = take(tt.text_token_batches(items, cache, batch_size=2, num_codes=K, seed=0), 2)
    via_dict = take(tt.text_token_batches(items, OnlyGetitem(full), batch_size=2, num_codes=K,
                                          seed=0), 2)
    for a, b in zip(via_cache, via_dict):
        np.testing.assert_array_equal(a["text_feature"], b["text_feature"])
        assert a["tokens"].shape == (2, tt.BLOCK_SIZE)  # the default block size, 51


def test_pipeline_refuses_bad_items(folder):
    items = tt.build_items(tt.read_token_index(folder))
    feats = features_for(items)
    with pytest.raises(DataError, match="no text-token item"):
        tt.text_token_batches([], feats, batch_size=2, num_codes=K, seed=0)
    with pytest.raises(DataError, match=r"outside \[0, 8\)"):
        tt.text_token_batches(items, feats, batch_size=2, num_codes=8, seed=0)
