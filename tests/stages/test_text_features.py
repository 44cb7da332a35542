"""The text-feature cache on the embedded dataset with the hashed encoder, and `bmocap
text-features` in-process."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bmocap_jax import fileio
from bmocap_jax.cli.main import main
from bmocap_jax.data import toy
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.generator.text import HashedTextEncoder
from bmocap_jax.stages import text_features as tf


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("toy") / "data"
    toy.write_toy_dataset(root, clips=20, seed=0, progress=False)
    return root


def caption_texts(root: Path) -> set[str]:
    """Every caption text of the clips in all.txt, read straight from the files."""
    ids = (root / "all.txt").read_text().split()
    return {
        line.split("#")[0].strip()
        for i in ids
        for line in (root / "texts" / f"{i}.txt").read_text().splitlines()
        if line.strip()
    }


@pytest.fixture(scope="module")
def cache(data, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cache")
    tf.write_text_features(data, out, HashedTextEncoder(), progress=False)
    return out


def test_cache_holds_every_distinct_caption_once(data, cache):
    feats, meta = tf.load_text_features(cache)
    texts = caption_texts(data)
    assert set(feats.rows) == texts and len(feats) == meta["count"] == len(texts)
    assert meta["caption_lines"] > len(texts)  # the toy set repeats captions: encoded once
    ordered = sorted(texts)
    np.testing.assert_array_equal(feats.lookup(ordered), HashedTextEncoder().encode(ordered))
    np.testing.assert_array_equal(feats[ordered[0]], feats.lookup([ordered[0]])[0])
    assert feats.dim == 512 and ordered[0] in feats and "no such caption" not in feats
    enc = HashedTextEncoder()
    assert meta["encoder"] == {
        "kind": "hashed",
        "name": enc.name,
        "fingerprint": enc.fingerprint,
        "dim": 512,
    }
    assert meta["dataset"] == str(data.resolve()) and meta["clips"] == 20
    assert sorted(p.name for p in cache.iterdir()) == [tf.INDEX_FILE, tf.FEATURES_FILE]


def test_lookup_names_a_missing_caption(cache):
    feats, _ = tf.load_text_features(cache)
    known = next(iter(feats.rows))
    with pytest.raises(DataError, match="'a cat dances' .*not in the text-feature cache"):
        feats.lookup([known, "a cat dances"])
    with pytest.raises(DataError, match="a cat dances"):
        feats["a cat dances"]


def test_fingerprint_mismatch_is_refused(cache):
    tf.load_text_features(cache, fingerprint=HashedTextEncoder().fingerprint)
    with pytest.raises(DataError, match="made by encoder 'hashed-512'"):
        tf.load_text_features(cache, fingerprint=HashedTextEncoder(dim=64).fingerprint)


def _copy(cache: Path, dst: Path) -> Path:
    dst.mkdir()
    for p in cache.iterdir():
        (dst / p.name).write_bytes(p.read_bytes())
    return dst


def test_missing_or_corrupt_cache(cache, tmp_path):
    with pytest.raises(DataError, match="no text-feature cache"):
        tf.load_text_features(tmp_path / "nowhere")
    bad_json = _copy(cache, tmp_path / "json")
    (bad_json / tf.INDEX_FILE).write_text("{ not json")
    with pytest.raises(DataError, match="corrupt"):
        tf.load_text_features(bad_json)
    truncated = _copy(cache, tmp_path / "short")
    blob = (truncated / tf.FEATURES_FILE).read_bytes()
    (truncated / tf.FEATURES_FILE).write_bytes(blob[: len(blob) // 2])
    with pytest.raises(DataError, match="unreadable"):
        tf.load_text_features(truncated)
    no_features = _copy(cache, tmp_path / "nofeat")
    (no_features / tf.FEATURES_FILE).unlink()
    with pytest.raises(DataError, match="file not found"):
        tf.load_text_features(no_features)
    other_rows = _copy(cache, tmp_path / "rows")
    index = json.loads((other_rows / tf.INDEX_FILE).read_text())
    index["captions"] = {k: 0 for k in index["captions"]}
    (other_rows / tf.INDEX_FILE).write_text(json.dumps(index))
    with pytest.raises(DataError, match="caption rows"):
        tf.load_text_features(other_rows)


def test_features_from_another_run_are_refused(data, cache, tmp_path):
    other = _copy(cache, tmp_path / "other")
    tf.write_text_features(data, tmp_path / "dim64", HashedTextEncoder(dim=64), progress=False)
    mixed = _copy(cache, tmp_path / "mixed")
    (mixed / tf.FEATURES_FILE).write_bytes((tmp_path / "dim64" / tf.FEATURES_FILE).read_bytes())
    with pytest.raises(DataError, match=r"index expects \(\d+, 512\)"):
        tf.load_text_features(mixed)
    same_shape = _copy(cache, tmp_path / "same_shape")
    feats, _ = tf.load_text_features(cache)
    fileio.save_tensors(same_shape / tf.FEATURES_FILE, {"features": feats.features + 1.0}, {})
    with pytest.raises(DataError, match="does not match"):
        tf.load_text_features(same_shape)
    tf.load_text_features(other)  # the untouched copy still reads


def test_cli_with_clip_weights(data, tmp_path, capsys):
    """A tiny random CLIP (safetensors) through the whole command; needs open_clip's tokenizer."""
    from bmocap_jax.fileio import file_sha256
    from bmocap_jax.interop import clip

    torch = pytest.importorskip("torch", reason="needs pip install 'bmocap_jax[clip]'")
    clip._let_torchvision_import_without_ops(torch)
    pytest.importorskip("open_clip", reason="needs pip install 'bmocap_jax[clip]'")
    from safetensors.numpy import save_file

    cfg = clip.CLIPTextConfig(width=64, layers=1, heads=1, mlp_width=128, embed_dim=32)
    rng = np.random.default_rng(0)
    state = {
        k: (0.05 * rng.standard_normal(s)).astype(np.float32)
        for k, s in clip.expected_shapes(cfg).items()
    }
    weights = tmp_path / "tiny_clip.safetensors"
    save_file(state, str(weights))
    out = tmp_path / "clip_cache"
    assert (
        main(
            [
                "text-features",
                str(data),
                "--out",
                str(out),
                "--clip",
                str(weights),
                "--batch-size",
                "16",
                "--no-progress",
            ]
        )
        == 0
    )
    feats, meta = tf.load_text_features(out, fingerprint=file_sha256(weights))
    assert meta["encoder"]["kind"] == "clip" and meta["encoder"]["dim"] == 32
    texts = sorted(feats.rows)[:3]
    direct = clip.load_clip(weights, batch_size=16).encode(texts)
    np.testing.assert_array_equal(feats.lookup(texts), direct)


def test_dataset_without_captions(tmp_path):
    root = tmp_path / "empty"
    root.mkdir()
    (root / "all.txt").write_text("000001\n")
    with pytest.raises(DataError, match="no captions"):
        tf.write_text_features(root, tmp_path / "out", HashedTextEncoder(), progress=False)
    with pytest.raises(DataError, match="does not exist"):
        tf.write_text_features(tmp_path / "nowhere", tmp_path / "out", HashedTextEncoder())


def test_build_encoder_choices(tmp_path):
    assert isinstance(tf.build_encoder("hashed", None), HashedTextEncoder)
    with pytest.raises(ConfigError, match="ViT-B-32.pt.*--clip PATH"):
        tf.build_encoder("clip", None)
    with pytest.raises(ConfigError, match="exclude each other"):
        tf.build_encoder("hashed", tmp_path / "ViT-B-32.pt")


def test_cli_hashed(data, tmp_path, capsys):
    out = tmp_path / "cli"
    assert (
        main(
            ["text-features", str(data), "--out", str(out), "--encoder", "hashed", "--no-progress"]
        )
        == 0
    )
    assert "caption features (hashed-512" in capsys.readouterr().out
    feats, meta = tf.load_text_features(out)
    assert len(feats) == len(caption_texts(data)) and meta["encoder"]["kind"] == "hashed"


def test_cli_without_weights_says_what_to_get(data, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["text-features", str(data), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "ViT-B-32.pt" in err and "--clip PATH" in err and "--encoder hashed" in err
    assert (
        main(
            ["text-features", str(data), "--out", str(out), "--clip", str(tmp_path / "ViT-B-32.pt")]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "CLIP weights not found" in err and str(tmp_path / "ViT-B-32.pt") in err
    assert not out.exists()
