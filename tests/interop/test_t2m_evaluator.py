"""Parity of the Flax evaluator with torch modules in the official state-dict layout, and the
torch-free evaluator folder read back by `load_evaluator`."""

from __future__ import annotations

import hashlib
import pickle
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from bmocap_jax import fileio
from bmocap_jax.configs.evaluator import EvaluatorModelConfig
from bmocap_jax.data.humanml3d import Caption
from bmocap_jax.data.text_motion import POS_CLASSES, Vocabulary, encode_captions
from bmocap_jax.errors import DataError
from bmocap_jax.evaluation import evaluator as ev
from bmocap_jax.evaluation.inference import Evaluator
from bmocap_jax.interop import t2m_evaluator as conv
from bmocap_jax.interop import torch_checkpoint as tc

try:
    import torch

    from tests.torch_reference import t2m_evaluator as ref
except ImportError:  # the torch-free tests below still run
    torch = ref = None

needs_torch = pytest.mark.skipif(
    torch is None, reason="needs torch (pip install 'bmocap_jax[torch]')"
)

TINY = dict(
    dim_pose=263,
    dim_word=12,
    dim_pos=15,
    mov_hidden=16,
    mov_latent=20,
    text_hidden=24,
    motion_hidden=28,
    coemb=10,
)


def _tiny_torch(seed: int = 0):
    torch.manual_seed(seed)
    nets = ref.build(**TINY)
    with torch.no_grad():  # non-trivial LayerNorm affine params, to test their mapping
        for net in nets[1:]:
            net.output_net[1].weight.uniform_(0.5, 1.5)
            net.output_net[1].bias.uniform_(-0.5, 0.5)
    for net in nets:
        net.eval()
    return nets


def _save_official(path: Path, nets) -> Path:
    movement, motion, text = nets
    torch.save(
        {
            "text_encoder": text.state_dict(),
            "motion_encoder": motion.state_dict(),
            "movement_encoder": movement.state_dict(),
            "opt_text_encoder": {},
            "opt_motion_encoder": {},
            "epoch": 3,
            "iter": 1234,
        },
        path,
    )
    return path


def _model(cfg: EvaluatorModelConfig) -> ev.TextMotionEvaluator:
    return ev.build_model(**vars(cfg))


def _motion_inputs(rng, lengths, t=40):
    x = rng.normal(size=(len(lengths), t, 263)).astype(np.float32)
    for i, n in enumerate(lengths):
        x[i, n:] = 0.0  # zero padding in normalised space, as the protocol
    return x, np.array(lengths, np.int64)


@needs_torch
def test_tiny_parity_motion_and_text(tmp_path):
    nets = _tiny_torch()
    params, cfg = conv.load_official_checkpoint(_save_official(tmp_path / "finest.tar", nets))
    assert cfg.dim_motion_hidden == 28 and cfg.dim_text_hidden == 24 and cfg.dim_word == 12
    model = _model(cfg)
    rng = np.random.default_rng(0)
    # Unsorted, varied lengths: packed sequences with enforce_sorted=False keep the order.
    x, lens = _motion_inputs(rng, [17, 40, 8, 36, 4, 23])
    want = ref.embed_motions(nets[0], nets[1], torch.from_numpy(x), torch.from_numpy(lens)).numpy()
    got = np.asarray(ev.embed_motions(params, x, lens, model=model))
    np.testing.assert_allclose(got, want, atol=1e-4, rtol=0)
    cap_lens = np.array([5, 22, 3, 12, 2], np.int64)
    wv = rng.normal(size=(5, 22, 12)).astype(np.float32)
    pos = np.eye(15, dtype=np.float32)[rng.integers(0, 15, size=(5, 22))]
    want_t = ref.embed_texts(
        nets[2], torch.from_numpy(wv), torch.from_numpy(pos), torch.from_numpy(cap_lens)
    ).numpy()
    got_t = np.asarray(ev.embed_texts(params, wv, pos, cap_lens, model=model))
    np.testing.assert_allclose(got_t, want_t, atol=1e-4, rtol=0)
    # Padding beyond cap_lens does not matter (packed): changing it leaves the output unchanged.
    wv2 = wv.copy()
    wv2[0, 5:] = 99.0
    np.testing.assert_allclose(
        np.asarray(ev.embed_texts(params, wv2, pos, cap_lens, model=model)), got_t, atol=1e-6
    )


@needs_torch
def test_official_sizes_names_and_shapes():
    torch.manual_seed(0)
    movement, motion, text = ref.build()
    expected = conv.expected_shapes(EvaluatorModelConfig())
    for key, net in (
        ("movement_encoder", movement),
        ("motion_encoder", motion),
        ("text_encoder", text),
    ):
        sd = {k: tuple(v.shape) for k, v in net.state_dict().items()}
        assert sd == expected[key], key
    assert sum(p.numel() for p in motion.parameters()) == pytest.approx(15.7e6, rel=0.01)
    assert sum(p.numel() for p in text.parameters()) == pytest.approx(4.1e6, rel=0.02)
    states = {
        k: {n: v.numpy() for n, v in net.state_dict().items()}
        for k, net in (
            ("movement_encoder", movement),
            ("motion_encoder", motion),
            ("text_encoder", text),
        )
    }
    params, cfg = conv.convert_state_dicts(states)
    assert cfg == EvaluatorModelConfig()
    abstract = ev.param_shapes(ev.OFFICIAL)
    assert jax.tree.map(lambda a: tuple(a.shape), params) == jax.tree.map(
        lambda a: tuple(a.shape), abstract
    )


@needs_torch
def test_state_dict_errors_name_the_problem(tmp_path):
    movement, motion, text = _tiny_torch()
    states = {
        k: {n: v.numpy() for n, v in net.state_dict().items()}
        for k, net in (
            ("movement_encoder", movement),
            ("motion_encoder", motion),
            ("text_encoder", text),
        )
    }
    broken = dict(states)
    broken["text_encoder"] = dict(states["text_encoder"])
    broken["text_encoder"]["gru.weight_hh_l0_typo"] = broken["text_encoder"].pop("gru.weight_hh_l0")
    broken["text_encoder"]["hidden"] = np.zeros((2, 1, 7), np.float32)
    with pytest.raises(DataError) as err:
        conv.convert_state_dicts(broken, "finest.tar")
    msg = str(err.value)
    assert "missing (1): gru.weight_hh_l0" in msg
    assert "unexpected (1): gru.weight_hh_l0_typo" in msg
    assert "hidden: (2, 1, 7) != expected (2, 1, 24)" in msg
    torch.save({"net": {}}, tmp_path / "other.pth")
    with pytest.raises(DataError, match="text_encoder"):
        conv.load_official_checkpoint(tmp_path / "other.pth")


def _fake_glove(folder: Path, words, dim, rng) -> np.ndarray:
    folder.mkdir()
    rows = rng.permutation(len(words))  # word k lives in row rows[k]
    vectors = rng.normal(size=(len(words), dim)).astype(np.float32)
    np.save(folder / "our_vab_data.npy", vectors)
    with open(folder / "our_vab_words.pkl", "wb") as f:
        pickle.dump(list(words), f)
    with open(folder / "our_vab_idx.pkl", "wb") as f:
        pickle.dump({w: int(r) for w, r in zip(words, rows)}, f)
    return vectors[rows]


@needs_torch
def test_convert_official_folder_is_torch_free_and_matches(tmp_path):
    nets = _tiny_torch(seed=1)
    ckpt = _save_official(tmp_path / "finest.tar", nets)
    rng = np.random.default_rng(1)
    words = ["sos", "eos", "unk", "a", "man", "walk", "forward", "left", "kick", "leg"]
    table = _fake_glove(tmp_path / "glove", words, 12, rng)
    meta = tmp_path / "meta"
    meta.mkdir()
    mean, std = (
        rng.normal(size=263).astype(np.float32),
        rng.uniform(0.5, 2.0, size=263).astype(np.float32),
    )
    np.save(meta / "mean.npy", mean)
    np.save(meta / "std.npy", std)
    out = conv.convert_official(ckpt, tmp_path / "evaluator", tmp_path / "glove", meta)
    assert sorted(p.name for p in out.iterdir()) == [
        "evaluator.json",
        "normalizer.safetensors",
        "params.safetensors",
        "text.safetensors",
        "vocab.json",
    ]

    captions = [
        Caption("a man walks forward", ("a/DET", "man/NOUN", "walk/VERB", "forward/ADV")),
        Caption(
            "a man kicks with the left leg",
            ("a/DET", "man/NOUN", "kick/VERB", "with/ADP", "the/DET", "left/ADJ", "leg/NOUN"),
        ),
    ]
    raw = rng.normal(size=(2, 36, 263)).astype(np.float32)
    lens = np.array([36, 21])
    # Torch side: the official wrapper's inputs built by hand.
    word_ids, pos_ids, sent_len = encode_captions(captions, _vocab(words))
    wv = torch.from_numpy(table[word_ids])
    pos = torch.from_numpy(np.eye(len(POS_CLASSES), dtype=np.float32)[pos_ids])
    want_t = ref.embed_texts(nets[2], wv, pos, torch.from_numpy(sent_len.astype(np.int64))).numpy()
    norm = np.zeros((2, 196, 263), np.float32)
    for i, n in enumerate(lens):
        norm[i, :n] = (raw[i, :n] - mean) / std
    want_m = ref.embed_motions(
        nets[0], nets[1], torch.from_numpy(norm), torch.from_numpy(lens)
    ).numpy()

    script = (
        "import sys, numpy as np\n"
        "sys.modules['torch'] = None  # any torch import fails\n"
        "from bmocap_jax.interop.t2m_evaluator import load_evaluator\n"
        "from bmocap_jax.data.humanml3d import Caption\n"
        f"e = load_evaluator({str(out)!r})\n"
        f"raw = np.load({str(tmp_path / 'raw.npy')!r})\n"
        "caps = [Caption('', tuple(l.split())) for l in sys.stdin.read().splitlines()]\n"
        f"np.save({str(tmp_path / 't.npy')!r}, e.embed_texts(caps))\n"
        f"np.save({str(tmp_path / 'm.npy')!r}, e.embed_motions_raw([raw[0, :36], raw[1, :21]]))\n"
    )
    np.save(tmp_path / "raw.npy", raw)
    proc = subprocess.run(
        [sys.executable, "-c", script],
        input="\n".join(" ".join(c.tokens) for c in captions),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    np.testing.assert_allclose(np.load(tmp_path / "t.npy"), want_t, atol=1e-4, rtol=0)
    np.testing.assert_allclose(np.load(tmp_path / "m.npy"), want_m, atol=1e-4, rtol=0)


def _vocab(words):
    return Vocabulary(tuple(words))


# --------------------------------------------------------------------------------------------
# Torch-free: the folder format, load_evaluator and the shared helpers


SIZES = EvaluatorModelConfig(
    dim_word=6,
    dim_movement_enc_hidden=8,
    dim_movement_latent=8,
    dim_text_hidden=7,
    dim_motion_hidden=9,
    dim_coemb_hidden=5,
)


def test_saved_folder_loads_as_the_same_evaluator(tmp_path):
    model = ev.model_from_config(SIZES)
    params = jax.tree.map(np.asarray, ev.init_params(model, jax.random.key(0)))
    rng = np.random.default_rng(0)
    vocab = _vocab(["sos", "eos", "unk", "a", "man", "walk"])
    vectors = rng.normal(size=(6, 6)).astype(np.float32)
    mean, std = (
        rng.normal(size=263).astype(np.float32),
        rng.uniform(0.5, 2, size=263).astype(np.float32),
    )
    conv.save_evaluator(
        tmp_path / "w" / "evaluator",
        params,
        SIZES,
        vocab,
        vectors,
        mean,
        std,
        text_kind="vocab",
        max_text_len=12,
        provenance={"source": "test"},
    )
    loaded = conv.load_evaluator(tmp_path / "w")  # a training workdir: its evaluator/ folder
    assert isinstance(loaded, Evaluator) and loaded.model == model
    assert loaded.max_text_len == 12 and loaded.max_motion_length == 196 and loaded.vocab == vocab
    assert loaded.meta["provenance"] == {"source": "test"}
    jax.tree.map(np.testing.assert_array_equal, jax.tree.map(np.asarray, loaded.params), params)
    np.testing.assert_array_equal(loaded.std, std)
    direct = Evaluator(
        model=model,
        params=params,
        vocab=vocab,
        word_vectors=vectors,
        mean=mean,
        std=std,
        max_text_len=12,
    )
    assert loaded.fingerprint == direct.fingerprint
    clips = [rng.normal(size=(n, 263)).astype(np.float32) for n in (40, 23)]
    np.testing.assert_array_equal(loaded.embed_motions_raw(clips), direct.embed_motions_raw(clips))
    # Without statistics: only normalised input is accepted.
    conv.save_evaluator(tmp_path / "plain", params, SIZES, vocab, vectors)
    plain = conv.load_evaluator(tmp_path / "plain")
    assert plain.mean is None and not (tmp_path / "plain" / "normalizer.safetensors").exists()
    with pytest.raises(DataError, match="no normalisation statistics"):
        plain.embed_motions_raw(clips)
    with pytest.raises(DataError, match="not an evaluator folder"):
        conv.load_evaluator(tmp_path)
    with pytest.raises(DataError, match="do not match"):
        conv.save_evaluator(tmp_path / "bad", params, SIZES, vocab, vectors[:, :5])


def test_flatten_sha256_and_meta_stats(tmp_path):
    tree = {"a": {"b": np.arange(3, dtype=np.int64), "c": {"d": np.ones((2, 2))}}, "e": np.zeros(1)}
    flat = tc.flatten(tree)
    assert sorted(flat) == ["a/b", "a/c/d", "e"] and all(
        v.dtype == np.float32 for v in flat.values()
    )
    back = tc.unflatten(flat)
    np.testing.assert_array_equal(back["a"]["c"]["d"], tree["a"]["c"]["d"])
    assert sorted(back["a"]) == ["b", "c"]
    (tmp_path / "f.bin").write_bytes(b"x" * 3_000_000)
    assert fileio.file_sha256(tmp_path / "f.bin") == hashlib.sha256(b"x" * 3_000_000).hexdigest()
    meta = tmp_path / "meta"
    meta.mkdir()
    np.save(meta / "Mean.npy", np.arange(4, dtype=np.float64))  # capitalised names are found too
    with pytest.raises(DataError, match="no std.npy"):
        tc.load_meta_stats(meta)
    np.save(meta / "std.npy", np.ones(4))
    mean, std = tc.load_meta_stats(str(meta))
    assert mean.dtype == std.dtype == np.float32
    np.testing.assert_array_equal(mean, np.arange(4))
