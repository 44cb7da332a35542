"""`tokenize_dataset` / `bmocap tokenize` with a tiny trained tokenizer on the toy dataset plus
hand-made edge clips: T2M-GPT's split and 40 <= frames < 200 rules, the seeded one-off crops,
batched == one by one, the index (written last, self-contained), the tokenizer hash, and the
folder read back into training batches."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from bmocap_jax import fileio
from bmocap_jax.cli.main import main
from bmocap_jax.configs import base as config_base
from bmocap_jax.configs import tokenizer as tc
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import pipelines, toy
from bmocap_jax.data import text_tokens as tt
from bmocap_jax.errors import DataError
from bmocap_jax.stages import tokenizer as driver

TINY = [
    "model.width=16",
    "model.code_dim=8",
    "model.num_codes=32",
    "model.depth=1",
    "data.batch_size=4",
    "data.window=32",
    "run.log_every=1",
    "run.checkpoint_every=2",
    "run.steps=2",
    "optim.warmup_steps=1",
]
TIMED = layout.Caption("a person waves twice", ("a/DET",), 1.3, 3.1)
# edge clips added to train.txt: (id, frames, has captions)
EDGES = [("short39", 39, True), ("edge40", 40, True), ("edge199", 199, True),
         ("long200", 200, True), ("nocap", 120, False)]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("toy") / "data"
    toy.write_toy_dataset(root, clips=20, seed=0, progress=False)
    train = layout.read_split(root, "train")
    pool = np.concatenate([layout.load_features(root, i) for i in train[:3]])
    caption = layout.Caption("someone moves", (), 0.0, 0.0)
    for clip_id, n, captioned in EDGES:
        layout.write_clip(root, clip_id, features=pool[:n],
                          captions=[caption] if captioned else None)
    layout.write_split(root, "train", train + [e[0] for e in EDGES])
    layout.write_split(root, "all", layout.read_split(root, "all") + [e[0] for e in EDGES])
    # a timed caption on the first train clip (the toy captions are all untimed)
    first = root / "texts" / f"{train[0]}.txt"
    first.write_text(first.read_text() + TIMED.to_line() + "\n")
    layout.write_split(root, "reversed", list(reversed(train + [e[0] for e in EDGES])))
    return root


@pytest.fixture(scope="module")
def workdir(data, tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("tok")
    driver.train(tc.get_config("cpu_small", TINY), work, data, progress=False)
    return work


@pytest.fixture(scope="module")
def tokenizer(workdir):
    return driver.load_tokenizer(workdir)


@pytest.fixture(scope="module")
def tokens(data, tokenizer, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tokens")
    driver.tokenize_dataset(tokenizer, data, out, progress=False)
    return out


def index_of(folder: Path) -> dict:
    return json.loads((folder / tt.INDEX_FILE).read_text())


def kept_train_ids(data: Path) -> list[str]:
    ids = []
    for clip_id in layout.read_split(data, "train"):
        n = layout.load_features(data, clip_id).shape[0]
        if 40 <= n < 200 and (data / "texts" / f"{clip_id}.txt").is_file():
            ids.append(clip_id)
    return ids


def test_train_split_and_the_40_200_rule(data, tokens):
    index = index_of(tokens)
    assert index["split"] == "train" and index["seed"] == 0
    ids = [c["id"] for c in index["clips"]]
    assert ids == kept_train_ids(data)
    assert "edge40" in ids and "edge199" in ids
    assert sorted(p.stem for p in tokens.glob("*.npy")) == sorted(ids)
    held_out = set(layout.read_split(data, "val") + layout.read_split(data, "test"))
    assert held_out and not held_out & set(ids)
    reasons = {s["id"]: s["reason"] for s in index["skipped"]}
    assert set(reasons) == {"short39", "long200", "nocap"}
    assert reasons["short39"] == "too short: 39 frames < 40"
    assert reasons["long200"] == "too long: 200 frames >= 200"
    assert reasons["nocap"].startswith("missing captions")
    assert index["counts"] == {"clips": len(ids), "skipped": 3, "too_short": 1,
                               "too_long": 1, "problems": 1}


def test_crops_are_seeded_per_clip(data, tokens, tokenizer):
    index = index_of(tokens)
    for clip in index["clips"]:
        n = layout.load_features(data, clip["id"]).shape[0]
        assert clip["source_frames"] == n and clip["frames"] == (n // 4) * 4
        assert 0 <= clip["offset"] <= n - clip["frames"] <= 3
        assert (clip["offset"], clip["frames"]) == driver.crop_window(0, clip["id"], n, 4)
        assert clip["num_tokens"] == clip["frames"] // 4
        assert np.load(tokens / f"{clip['id']}.npy").shape == (clip["num_tokens"],)
    offsets = {c["id"]: c["offset"] for c in index["clips"]}
    assert len(set(offsets.values())) > 1  # offsets do vary
    other = {c["id"]: driver.crop_window(5, c["id"], c["source_frames"], 4)[0]
             for c in index["clips"]}
    assert other != offsets  # ... and depend on the seed
    assert driver.crop_window(0, "edge40", 40, 4) == (0, 40)  # no room: offset 0


def test_order_and_batching_do_not_change_tokens(data, tokens, tokenizer, tmp_path):
    index = index_of(tokens)
    driver.tokenize_dataset(tokenizer, data, tmp_path, "reversed", batch_size=3, progress=False)
    rev = index_of(tmp_path)
    assert [c["id"] for c in rev["clips"]] == [c["id"] for c in reversed(index["clips"])]
    same = {c["id"]: (c["offset"], c["frames"]) for c in index["clips"]}
    assert {c["id"]: (c["offset"], c["frames"]) for c in rev["clips"]} == same
    for clip in index["clips"]:
        batched = np.load(tokens / f"{clip['id']}.npy")
        assert batched.dtype == np.int32
        np.testing.assert_array_equal(np.load(tmp_path / f"{clip['id']}.npy"), batched)
        o, m = clip["offset"], clip["frames"]
        alone = tokenizer.encode_raw(layout.load_features(data, clip["id"])[o : o + m])
        np.testing.assert_array_equal(alone, batched)  # one by one, no padding, no mask


def test_index_is_self_contained(data, tokens, tokenizer):
    index = index_of(tokens)
    assert index["format"] == tt.FORMAT and index["version"] == tt.VERSION
    assert index["tokenizer_config"] == json.loads(
        json.dumps(config_base.to_dict(tokenizer.config))
    )
    assert index["num_codes"] == 32 and index["downsampling"] == 4
    assert index["tokenizer_hash"] == driver.tokenizer_hash(tokenizer)
    assert index["dataset"] == str(data.resolve())
    for clip in index["clips"]:
        expected = layout.read_captions(data / "texts" / f"{clip['id']}.txt")
        assert clip["captions"] == [
            {"text": c.text, "tokens": list(c.tokens), "start": c.start, "end": c.end}
            for c in expected
        ]
    first = layout.read_split(data, "train")[0]
    timed = next(c for c in index["clips"] if c["id"] == first)["captions"][-1]
    assert (timed["text"], timed["start"], timed["end"]) == (TIMED.text, 1.3, 3.1)


def test_index_is_written_last(data, tokenizer, tmp_path, monkeypatch):
    writes = []
    save_npy, write_json = fileio.save_npy, fileio.write_json
    monkeypatch.setattr(fileio, "save_npy", lambda p, a: (writes.append(Path(p).name),
                                                          save_npy(p, a)))
    monkeypatch.setattr(fileio, "write_json", lambda p, o: (writes.append(Path(p).name),
                                                            write_json(p, o)))
    driver.tokenize_dataset(tokenizer, data, tmp_path, progress=False)
    assert writes[-1] == tt.INDEX_FILE and writes.count(tt.INDEX_FILE) == 1
    assert len(writes) == len(index_of(tmp_path)["clips"]) + 1
    # a run that fails half way leaves no index (not even the previous run's)
    calls = []

    def failing(padded, mask):
        calls.append(1)
        if len(calls) > 1:
            raise RuntimeError("interrupted")
        return tokenizer.encode_raw(padded, mask)

    broken = dataclasses.replace(tokenizer)
    broken.encode_raw = failing
    with pytest.raises(RuntimeError, match="interrupted"):
        driver.tokenize_dataset(broken, data, tmp_path, batch_size=4, progress=False)
    assert not (tmp_path / tt.INDEX_FILE).exists()
    with pytest.raises(DataError, match="no token index"):
        tt.read_token_index(tmp_path)


def test_other_tokenizer_and_other_k_are_refused(tokens, tokenizer):
    index = tt.read_token_index(tokens)
    own = driver.tokenizer_hash(tokenizer)
    tt.check_tokenizer(index, own, tokenizer.num_codes)
    variables = jax.tree_util.tree_map(lambda x: x, tokenizer.variables)
    book = np.array(variables["codebook"]["quantizer"]["codewords"])
    book[0, 0] += 0.5
    variables["codebook"]["quantizer"]["codewords"] = book
    other = dataclasses.replace(tokenizer, variables=variables)
    theirs = driver.tokenizer_hash(other)
    assert theirs != own  # same config, other weights
    with pytest.raises(DataError, match=f"made by tokenizer {own[:12]}.*{theirs[:12]}"):
        tt.check_tokenizer(index, theirs, tokenizer.num_codes)
    with pytest.raises(DataError, match="K = 32 codes, expected K = 512"):
        tt.check_tokenizer(index, own, 512)


def test_folder_reads_back_into_batches(tokens, data):
    from bmocap_jax.generator.text import HashedTextEncoder
    from bmocap_jax.stages import text_features

    index = tt.read_token_index(tokens)
    items, report = tt.build_items_report(index)
    first = layout.read_split(data, "train")[0]
    timed = next(it for it in items if it.clip_id == first and it.name != first)
    # int(1.3 * 20 / 4) = int(6.5) = 6, int(3.1 * 20 / 4) = int(15.5) = 15
    assert (timed.start, timed.stop, timed.captions) == (6, 15, (TIMED.text,))
    np.testing.assert_array_equal(timed.tokens, np.load(tokens / f"{first}.npy")[6:15])
    assert report["timed_items"] == 1 and report["whole_clip_items"] == len(index["clips"])
    cache_dir = tokens.parent / "cache"
    text_features.write_text_features(data, cache_dir, HashedTextEncoder(), progress=False)
    cache, _ = text_features.load_text_features(cache_dir)
    ds = tt.text_token_batches(items, cache, batch_size=4, num_codes=32, seed=0)
    batch = next(pipelines.iterate(ds))
    assert batch["text_feature"].shape == (4, 512) and batch["tokens"].shape == (4, 51)
    rows, length = np.arange(51)[None, :], batch["length"][:, None]
    assert (batch["tokens"][rows < length] < 32).all()  # codes
    assert (batch["tokens"][rows == length] == 32).all()  # END
    assert (batch["tokens"][rows > length] == 33).all()  # PAD


def test_cli_tokenize(data, workdir, tmp_path, capsys):
    out = tmp_path / "tok"
    args = ["tokenize", "--workdir", str(workdir), "--data", str(data), "--out", str(out),
            "--no-progress"]
    assert main(args + ["--seed", "3", "--batch-size", "5"]) == 0
    printed = capsys.readouterr().out
    index = index_of(out)
    assert f"wrote {len(index['clips'])} token files" in printed
    assert "skipped 3 clips: 1 too short (< 40 frames), 1 too long (>= 200 frames), " \
           "1 missing or broken" in printed
    assert index["split"] == "train" and index["seed"] == 3
    assert {c["id"]: c["offset"] for c in index["clips"]} == {
        c["id"]: driver.crop_window(3, c["id"], c["source_frames"], 4)[0]
        for c in index["clips"]
    }
    assert main(args + ["--split", "test"]) == 0
    test_index = index_of(out)
    assert test_index["split"] == "test"
    assert [c["id"] for c in test_index["clips"]] == layout.read_split(data, "test")
