"""T2M-GPT checkpoints -> Flax: parity with torch modules in T2M-GPT's exact state-dict layout."""

from __future__ import annotations

import json
import pickle
import sys
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax.configs import tokenizer as tc
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.generator import gpt as gpt_lib
from bmocap_jax.infra.state import TrainState, count_params
from bmocap_jax.interop import t2mgpt
from bmocap_jax.tokenizer import steps

torch = pytest.importorskip("torch")

from tests.torch_reference import t2mgpt as ref  # noqa: E402  (needs torch)

VQ_TINY = dict(num_codes=64, code_dim=16, width=32, down_t=2, depth=3)
GPT_TINY = dict(
    num_codes=16, embed_dim=64, clip_dim=16, block_size=11, num_layers=2, n_head=4, fc_rate=2
)
PARITY: dict[str, float] = {}  # measured max errors (printed at the end of the module)


@pytest.fixture(scope="module")
def vq_torch():
    torch.manual_seed(0)
    net = ref.HumanVQVAE(**VQ_TINY)
    step = ref.make_vq_train_step(net)
    x = torch.randn(4, 64, 263)
    loss = step(x)  # the first training batch initialises the codebook from its latents
    assert np.isfinite(loss) and bool(torch.any(net.vqvae.quantizer.codebook != 0))
    net.eval()
    return net


@pytest.fixture(scope="module")
def gpt_torch():
    torch.manual_seed(5)
    net = ref.Text2MotionTransformer(**GPT_TINY)
    with torch.no_grad():  # decisive logits and non-trivial LayerNorms, to test every mapping
        for name, p in net.named_parameters():
            if name.endswith("weight") and p.ndim == 2:
                p.mul_(4.0)
            if ".ln" in name:
                p.add_(0.1 * torch.randn_like(p))
    net.eval()
    clip = torch.randn(8, 16) * torch.linspace(0.2, 4, 8)[:, None]
    return net, clip


@pytest.fixture(scope="module")
def files(tmp_path_factory, vq_torch, gpt_torch):
    root = tmp_path_factory.mktemp("t2mgpt")
    torch.save({"net": vq_torch.state_dict()}, root / "net_last.pth")
    torch.save({"trans": gpt_torch[0].state_dict(), "nb_iter": 300000}, root / "net_best_fid.pth")
    meta = root / "meta"
    meta.mkdir()
    rng = np.random.default_rng(3)
    np.save(meta / "mean.npy", rng.normal(size=263).astype(np.float32))
    np.save(meta / "std.npy", rng.uniform(0.2, 2.0, size=263).astype(np.float32))
    return root


def _motion(shape, seed=0):
    return np.random.default_rng(seed).normal(size=shape).astype(np.float32)


def test_vq_codes_identical_and_decode_close(vq_torch, files):
    vq = t2mgpt.load_vqvae(files / "net_last.pth")
    assert (
        vq.config.model.num_codes,
        vq.config.model.code_dim,
        vq.config.model.width,
        vq.config.model.down_t,
        vq.config.model.depth,
        vq.config.model.stride_t,
        vq.config.model.input_dim,
    ) == (64, 16, 32, 2, 3, 2, 263)
    for shape in ((3, 64, 263), (2, 40, 263)):  # several clips per call
        x = _motion(shape, seed=shape[1])
        with torch.no_grad():
            want = vq_torch.encode(torch.from_numpy(x)).numpy()
            want_rec = vq_torch.forward_decoder(torch.from_numpy(want)).numpy()
        codes = np.asarray(vq.encode_normalized(x))
        assert codes.dtype == np.int32 and codes.shape == (shape[0], shape[1] // 4)
        assert len(np.unique(want)) > 8  # a meaningful assignment, not one code everywhere
        np.testing.assert_array_equal(codes, want)
        rec = np.asarray(vq.decode_normalized(want))
        err = float(np.abs(rec - want_rec).max())
        PARITY["vq decode max abs"] = max(PARITY.get("vq decode max abs", 0.0), err)
        assert rec.shape == shape and err < 1e-4
    np.testing.assert_array_equal(
        np.asarray(vq.encode_normalized(x[0])), want[0]
    )  # a single (T, 263) clip


def test_vq_gradients_equal_torch_autograd(vq_torch):
    """Encoder -> decoder (the quantizer aside) of converted weights: every parameter's gradient
    of sum(recon * probe) matches torch's autograd (the hand-written convolution backward, the
    polyphase upsampling convolution and the strided convolution included)."""
    net = ref.HumanVQVAE(**VQ_TINY)
    net.load_state_dict(vq_torch.state_dict())
    x = torch.from_numpy(_motion((3, 32, 263), seed=9))
    probe = torch.from_numpy(_motion((3, 32, 263), seed=10))
    net.zero_grad()
    recon = net.vqvae.decoder(net.vqvae.encoder(x.permute(0, 2, 1))).permute(0, 2, 1)
    (recon * probe).sum().backward()
    sd = {k: v.detach().numpy() for k, v in net.state_dict().items()}
    grads_sd = dict(sd, **{k: p.grad.numpy() for k, p in net.named_parameters()})
    converted, cfg = t2mgpt.convert_vq_state_dict(sd)
    want, _ = t2mgpt.convert_vq_state_dict(grads_sd)
    model = steps.build_model(cfg, tc.QuantizerConfig())
    params = t2mgpt.vq_variables(converted)["params"]

    def loss(p):
        out = model.apply({"params": p}, jnp.asarray(x.numpy()),
                          method=lambda m, v: m.decoder(m.encoder(v)))
        return jnp.sum(out * jnp.asarray(probe.numpy()))

    got = jax.jit(jax.grad(loss))(params)
    flat_got = jax.tree_util.tree_flatten_with_path(got)[0]
    flat_want = dict(jax.tree_util.tree_flatten_with_path(want["params"])[0])
    assert len(flat_got) == len(flat_want) == len(list(net.parameters()))
    worst = 0.0
    for path, g in flat_got:
        w = np.asarray(flat_want[path])
        err = float(np.abs(np.asarray(g) - w).max() / np.abs(w).max())
        worst = max(worst, err)
        assert err < 1e-4, (jax.tree_util.keystr(path), err)
    PARITY["vq gradient max rel"] = worst


def test_transformer_logits_full_short_and_empty(gpt_torch, files):
    net, clip = gpt_torch
    gpt = t2mgpt.load_transformer(files / "net_best_fid.pth", n_head=4)
    assert gpt.config == gpt_lib.GPTConfig(**GPT_TINY, dropout=0.1)
    rng = np.random.default_rng(0)
    c = clip[:3].numpy()
    for length in (10, 3, 0):  # full (block_size - 1), short, empty (text slot only)
        idx = rng.integers(0, 18 if length else 1, size=(3, length))  # codes, END and PAD all embed
        with torch.no_grad():
            want = net(torch.from_numpy(idx), torch.from_numpy(c)).numpy()
        got = np.asarray(gpt.logits(c, idx))
        assert got.shape == (3, length + 1, 17)
        scale = float(np.abs(want).max())
        err = float(np.abs(got - want).max())
        PARITY[f"gpt logits max abs (L={length}, |logit| <= {scale:.0f})"] = err
        assert err < 1e-4


def test_greedy_sampling_matches_the_torch_loop(gpt_torch, files):
    net, clip = gpt_torch
    gpt = t2mgpt.load_transformer(files / "net_best_fid.pth", n_head=4)
    tokens, lengths = (np.asarray(a) for a in gpt.sample(clip.numpy()))
    want = []
    for i in range(clip.shape[0]):
        try:
            want.append(ref.greedy_sample(net, clip[i : i + 1]))
        except ValueError:  # END first: T2M-GPT's evaluators use the single token 1
            want.append([1])
    raw = [len(w) for w in want]
    assert 1 in raw and 10 in raw and any(1 < n < 10 for n in raw)  # early ENDs and full rows
    assert lengths.tolist() == raw
    for row, w in zip(tokens, want):
        assert row[: len(w)].tolist() == w and np.all(row[len(w) :] == 17)
    _, kept = gpt.sample(clip.numpy(), empty="keep")
    assert 0 in np.asarray(kept).tolist()  # some row picked END first (torch raised there)
    with pytest.raises(ValueError, match="END was the first pick"):
        gpt.sample(clip.numpy(), empty="raise")
    with pytest.raises(ValueError, match="key"):
        gpt.sample(clip.numpy(), greedy=False)
    sampled, _ = gpt.sample(clip.numpy(), key=jax.random.key(0), greedy=False)
    again, _ = gpt.sample(clip.numpy(), key=jax.random.key(0), greedy=False)
    np.testing.assert_array_equal(np.asarray(sampled), np.asarray(again))


def _shapes(net) -> dict:
    return {k: tuple(v.shape) for k, v in net.state_dict().items()}


def _zeros_like_shapes(shapes: dict) -> dict:
    return {k: np.broadcast_to(np.float32(0), s) for k, s in shapes.items()}  # no memory


@pytest.mark.parametrize(
    "kw, entries",
    [
        (dict(num_codes=2048), 67),  # the paper's tokenizer
        (dict(num_codes=512), 67),  # T2M-GPT's released tokenizer
        (
            dict(input_dim=251, num_codes=32, code_dim=8, width=24, down_t=3, depth=2),
            None,
        ),  # KIT-sized variant
    ],
)
def test_vq_layout_names_and_shapes_without_a_forward(kw, entries):
    with torch.device("meta"):
        net = ref.HumanVQVAE(**kw)
    shapes = _shapes(net)
    if entries is not None:
        assert len(shapes) == entries
    cfg = t2mgpt.infer_vq_config(_zeros_like_shapes(shapes))
    want = dict(input_dim=263, width=512, code_dim=512, down_t=2, depth=3) | kw
    assert {k: getattr(cfg, k) for k in want} == want
    assert t2mgpt.vq_expected_shapes(cfg) == shapes
    converted, _ = t2mgpt.convert_vq_state_dict(_zeros_like_shapes(shapes))
    model = steps.build_model(cfg, tc.QuantizerConfig())
    abstract = jax.eval_shape(
        lambda: model.init({"params": jax.random.key(0)}, jnp.zeros((1, 64, cfg.input_dim)))
    )
    got = jax.tree.map(lambda a: a.shape, converted["params"])
    assert got == jax.tree.map(lambda a: a.shape, abstract["params"])
    assert converted["codebook_raw"].shape == abstract["codebook"]["quantizer"]["codewords"].shape
    if kw.get("num_codes") == 2048:
        assert count_params(abstract["params"]) == 19_436_807


def test_readme_transformer_names_and_shapes_without_a_forward():
    with torch.device("meta"):
        net = (
            ref.Text2MotionTransformer()
        )  # the README command: K 512, E 1024, block 51, 9 + 9 layers, 16 heads
    shapes = _shapes(net)
    assert len(shapes) == 314 and sum(p.numel() for p in net.parameters()) == 228_415_488
    sd = _zeros_like_shapes(shapes)
    sd["trans_base.pos_embed.embed"] = gpt_lib.sinusoid_table(51, 1024)[:, None, :]
    for name in shapes:
        if name.endswith("attn.mask"):
            sd[name] = np.tril(np.ones((51, 51), np.float32))[None, None]
    params, cfg = t2mgpt.convert_gpt_state_dict(sd)
    assert cfg == gpt_lib.T2MGPT_README  # n_head 16 = 1024 // 64
    assert t2mgpt.gpt_expected_shapes(cfg) == shapes
    abstract = gpt_lib.param_shapes(gpt_lib.build_model(cfg))
    assert jax.tree.map(lambda a: a.shape, params) == jax.tree.map(lambda a: a.shape, abstract)
    # the dropped entries are exactly the unused learned table and the two fixed buffers
    assert count_params(abstract) == 228_415_488 - 2 * 51 * 1024
    assert set(shapes) - set(t2mgpt.gpt_name_map(cfg)) == set(t2mgpt.gpt_dropped(cfg))


def test_bad_checkpoints_list_missing_unexpected_and_misshaped(
    vq_torch, gpt_torch, files, tmp_path
):
    sd = {k: v.numpy() for k, v in vq_torch.state_dict().items()}
    sd.pop("vqvae.decoder.model.6.bias")
    sd["vqvae.decoder.model.9.weight"] = np.zeros((3, 3, 3), np.float32)
    sd["vqvae.encoder.model.2.1.model.1.conv2.weight"] = np.zeros((32, 32, 3), np.float32)
    with pytest.raises(DataError) as err:
        t2mgpt.convert_vq_state_dict(sd, "net_last.pth")
    msg = str(err.value)
    assert "net_last.pth" in msg
    assert "missing (1): vqvae.decoder.model.6.bias" in msg
    assert "unexpected (1): vqvae.decoder.model.9.weight" in msg
    assert (
        "vqvae.encoder.model.2.1.model.1.conv2.weight: (32, 32, 3) != expected (32, 32, 1)" in msg
    )

    gsd = {k: v.numpy() for k, v in gpt_torch[0].state_dict().items()}
    gsd.pop("trans_head.ln_f.bias")
    gsd["trans_base.blocks.0.attn.key.weight"] = np.zeros((64, 32), np.float32)
    gsd["trans_head.head.bias"] = np.zeros((17,), np.float32)
    with pytest.raises(DataError) as err:
        t2mgpt.convert_gpt_state_dict(gsd, "net_best_fid.pth", n_head=4)
    msg = str(err.value)
    assert (
        "missing (1): trans_head.ln_f.bias" in msg and "unexpected (1): trans_head.head.bias" in msg
    )
    assert "trans_base.blocks.0.attn.key.weight: (64, 32) != expected (64, 64)" in msg

    gsd = {k: v.numpy().copy() for k, v in gpt_torch[0].state_dict().items()}
    gsd["trans_base.pos_embed.embed"] += 0.01
    with pytest.raises(DataError, match="not the fixed sinusoid"):
        t2mgpt.convert_gpt_state_dict(gsd, n_head=4)
    with pytest.raises(DataError, match="expected a dict with key 'net'"):
        t2mgpt.load_vqvae(files / "net_best_fid.pth")
    with pytest.raises(DataError, match="not a T2M-GPT VQ-VAE state dict"):
        t2mgpt.convert_vq_state_dict({"foo.weight": np.zeros(3)})
    assert (t2mgpt.default_n_head(1024), t2mgpt.default_n_head(512)) == (16, 8)
    with pytest.raises(ConfigError, match="pass n_head"):
        t2mgpt.default_n_head(48)  # shapes never show the head count


def test_converted_folder_round_trip_without_torch(
    vq_torch, gpt_torch, files, tmp_path, monkeypatch
):
    out = tmp_path / "converted"
    t2mgpt.convert(out, vq=files / "net_last.pth", meta=files / "meta")
    manifest = t2mgpt.convert(
        out, trans=files / "net_best_fid.pth", n_head=4
    )  # adds a part, keeps the others
    assert (
        manifest["vqvae"]
        and manifest["normalizer"]
        and manifest["transformer"]["model"]["n_head"] == 4
    )
    assert (
        manifest["vqvae"]["source"]["file"] == "net_last.pth"
        and len(manifest["vqvae"]["source"]["sha256"]) == 64
    )
    assert "trans_base.pos_embedding.weight" in manifest["transformer"]["dropped"]
    assert sorted(p.name for p in out.iterdir()) == [
        "normalizer.safetensors",
        "t2mgpt.json",
        "transformer.safetensors",
        "vqvae.safetensors",
    ]
    x = _motion((2, 48, 263), seed=9)
    net, clip = gpt_torch
    idx = np.random.default_rng(1).integers(0, 16, size=(2, 6))
    with torch.no_grad():
        want_codes = vq_torch.encode(torch.from_numpy(x)).numpy()
        want_rec = vq_torch.forward_decoder(torch.from_numpy(want_codes)).numpy()
        want_logits = net(torch.from_numpy(idx), clip[:2]).numpy()
    want_tokens = np.asarray(
        t2mgpt.load_transformer(files / "net_best_fid.pth", n_head=4).sample(clip.numpy())[0]
    )

    monkeypatch.setitem(sys.modules, "torch", None)  # any torch import now fails
    with pytest.raises(DataError, match="needs PyTorch"):
        t2mgpt.load_vqvae(files / "net_last.pth")
    vq = t2mgpt.load_vqvae(out)
    np.testing.assert_array_equal(np.asarray(vq.encode_normalized(x)), want_codes)
    np.testing.assert_allclose(
        np.asarray(vq.decode_normalized(want_codes)), want_rec, atol=1e-4, rtol=0
    )
    cb = vq.variables["codebook"]["quantizer"]
    np.testing.assert_array_equal(
        np.asarray(cb["codewords"]), vq_torch.vqvae.quantizer.codebook.numpy()
    )
    assert bool(cb["initialized"]) and np.all(np.asarray(cb["ema_count"]) == 1.0)
    np.testing.assert_array_equal(np.asarray(cb["ema_sum"]), np.asarray(cb["codewords"]))
    mean, std = np.load(files / "meta" / "mean.npy"), np.load(files / "meta" / "std.npy")
    np.testing.assert_array_equal(np.asarray(vq.normalizer.mean), mean)
    np.testing.assert_array_equal(np.asarray(vq.normalizer.std), std)
    raw = x * std + mean  # unnormalised features through the project's Tokenizer
    np.testing.assert_array_equal(vq.encode_raw(raw), want_codes)
    gpt = t2mgpt.load_transformer(out)
    np.testing.assert_allclose(
        np.asarray(gpt.logits(clip[:2].numpy(), idx)), want_logits, atol=1e-4, rtol=0
    )
    tokens, lengths = gpt.sample(clip.numpy())
    np.testing.assert_array_equal(np.asarray(tokens), want_tokens)
    motions, frames = vq.decode_samples_normalized(
        tokens, lengths
    )  # PAD is masked: each row as if alone
    assert motions.shape == (8, 40, 263) and np.all(
        np.asarray(frames).sum(1) == 4 * np.asarray(lengths)
    )
    for i in (0, 6, 7):
        n = int(lengths[i])
        alone = np.asarray(vq.decode_normalized(np.asarray(tokens)[i, :n]))
        np.testing.assert_allclose(np.asarray(motions)[i, : 4 * n], alone, atol=1e-5, rtol=0)


def _tiny_evaluator(folder: Path) -> tuple[Path, Path]:
    from tests.torch_reference import t2m_evaluator as eref

    torch.manual_seed(0)
    movement, motion, text = eref.build(
        dim_word=12, mov_hidden=16, mov_latent=20, text_hidden=24, motion_hidden=28, coemb=10
    )
    ckpt = folder / "finest.tar"
    torch.save({"text_encoder": text.state_dict(), "motion_encoder": motion.state_dict(),
                "movement_encoder": movement.state_dict(), "epoch": 1, "iter": 2}, ckpt)
    glove = folder / "glove"
    glove.mkdir()
    words = ["sos", "eos", "unk", "walk"]
    np.save(
        glove / "our_vab_data.npy", np.random.default_rng(0).normal(size=(4, 12)).astype(np.float32)
    )
    with open(glove / "our_vab_words.pkl", "wb") as f:
        pickle.dump(words, f)
    with open(glove / "our_vab_idx.pkl", "wb") as f:
        pickle.dump({w: i for i, w in enumerate(words)}, f)
    return ckpt, glove


def test_cli_import_everything_and_clear_errors(files, tmp_path, capsys):
    from bmocap_jax.cli.main import main
    from bmocap_jax.interop.t2m_evaluator import read_evaluator

    ckpt, glove = _tiny_evaluator(tmp_path)
    out = tmp_path / "t2mgpt"
    status = main(
        [
            "import-t2mgpt",
            "--vq",
            str(files / "net_last.pth"),
            "--trans",
            str(files / "net_best_fid.pth"),
            "--n-head",
            "4",
            "--evaluator",
            str(ckpt),
            "--glove",
            str(glove),
            "--meta",
            str(files / "meta"),
            "--out",
            str(out),
        ]
    )
    assert status == 0
    printed = capsys.readouterr().out
    assert "vqvae: K 64" in printed and "4 heads (given" in printed
    manifest = json.loads((out / "t2mgpt.json").read_text())
    assert manifest["evaluator"]["folder"] == "evaluator"
    ev = read_evaluator(out / "evaluator")
    assert ev.model.dim_motion_hidden == 28 and ev.mean is not None

    status = main(
        [
            "import-t2mgpt",
            "--trans",
            str(tmp_path / "missing.pth"),
            "--evaluator",
            str(ckpt),
            "--out",
            str(tmp_path / "bad"),
        ]
    )
    err = capsys.readouterr().err
    assert status == 2
    assert "missing.pth: file not found" in err and "--evaluator needs --glove" in err
    assert not (tmp_path / "bad").exists()  # nothing written


def test_fine_tuning_from_converted_weights_keeps_the_codebook(vq_torch, files, tmp_path):
    from bmocap_jax.stages import tokenizer as driver

    out = t2mgpt.convert(tmp_path / "converted", vq=files / "net_last.pth")
    assert out["vqvae"]
    cfg = tc.get_config(
        "cpu_small",
        [
            "model.width=32",
            "model.code_dim=16",
            "model.num_codes=64",
            "model.depth=3",
            "data.normalization=evaluator",
            "data.window=32",
            "data.batch_size=4",
        ],
    )
    model = steps.build_model(cfg.model, cfg.quantizer)
    tx = steps.make_optimizer(cfg.optim, cfg.run.steps)
    zeros = jax.tree.map(
        jnp.zeros_like, t2mgpt.load_vqvae(tmp_path / "converted").variables["params"]
    )
    fresh = TrainState.create(
        zeros, tx, {}
    )  # what train() passes: a fresh state of the same shapes
    state, _ = driver._init_from(tmp_path / "converted", fresh, cfg)
    assert not np.array_equal(np.asarray(state.params["decoder"]["model_0"]["kernel"]),
                              np.asarray(fresh.params["decoder"]["model_0"]["kernel"]))
    loaded = np.asarray(state.collections["codebook"]["quantizer"]["codewords"])
    np.testing.assert_array_equal(loaded, vq_torch.vqvae.quantizer.codebook.numpy())
    batch = {
        "features": jnp.asarray(_motion((4, 32, 263), seed=4)),
        "source": jnp.zeros((4,), jnp.int32),
    }
    new, metrics = jax.jit(
        lambda s, b: steps.train_step(s, b, model=model, tx=tx, loss=cfg.loss, seed=0)
    )(state, batch)
    cb = jax.tree.map(np.asarray, new.collections["codebook"]["quantizer"])
    assert bool(cb["initialized"]) and int(new.step) == 1
    codes = np.asarray(steps.encode(state.variables(), batch["features"], None, model)).reshape(-1)
    hits = np.bincount(codes, minlength=64)
    mu = cfg.quantizer.mu
    # EMA from the loaded codebook: untouched codes keep mu x codebook (a re-initialisation would
    # not)
    np.testing.assert_allclose(cb["ema_sum"][hits == 0], mu * loaded[hits == 0], rtol=1e-6)
    np.testing.assert_allclose(cb["ema_count"], mu + (1 - mu) * hits, rtol=1e-6)
    live = cb["ema_count"] >= 1.0
    assert live.any() and (~live).any()
    np.testing.assert_allclose(
        cb["codewords"][live], cb["ema_sum"][live] / cb["ema_count"][live, None], rtol=1e-5
    )
    assert np.isfinite(float(metrics["loss"]))

    with pytest.raises(ConfigError, match="num_codes"):
        driver._init_from(
            tmp_path / "converted", fresh, tc.apply_overrides(cfg, ["model.num_codes=128"])
        )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        driver._init_from(
            files / "net_last.pth", fresh, tc.apply_overrides(cfg, ["data.normalization=dataset"])
        )
    assert any("normalisation" in str(w.message) for w in caught)


def test_report_parity():
    """Prints the measured parity errors (collected by the tests above; -s shows them)."""
    for name, value in PARITY.items():
        print(f"{name}: {value:.3g}")
    assert all(v < 1e-4 for v in PARITY.values())
