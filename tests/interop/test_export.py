"""Export to T2M-GPT's torch layout: round trip through the loaders, strict load into the torch
reference modules (T2M-GPT's module names), config.json, mean/std, atomic writing and the CLI."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax import fileio
from bmocap_jax.configs import tokenizer as tc
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.features.normalization import Normalizer
from bmocap_jax.generator import gpt as gpt_lib
from bmocap_jax.generator.inference import Generator
from bmocap_jax.interop import t2mgpt
from bmocap_jax.stages import export as export_stage
from bmocap_jax.tokenizer import steps
from bmocap_jax.tokenizer.inference import Tokenizer

torch = pytest.importorskip("torch")

from tests.torch_reference import t2mgpt as ref  # noqa: E402  (needs torch)

VQ = tc.ModelConfig(input_dim=263, width=16, code_dim=8, num_codes=16, down_t=2, stride_t=2,
                    depth=2, dilation_growth=3, activation="relu")
GPT = gpt_lib.GPTConfig(num_codes=16, embed_dim=32, block_size=9, num_layers=1, n_head=2)
FILES = ["config.json", "mean.npy", "std.npy", "trans.pth", "vqvae.pth"]


def _noisy(tree, seed: int, scale: float):
    """Every leaf moved by N(0, scale) (or drawn from it, for abstract leaves): biases, LayerNorms
    and tables all differ from their init, so a wrong mapping of any entry shows."""
    rng = np.random.default_rng(seed)

    def move(a):
        base = 0.0 if isinstance(a, jax.ShapeDtypeStruct) else np.asarray(a, np.float32)
        return jnp.asarray(base + scale * rng.normal(size=a.shape), jnp.float32)

    return jax.tree.map(move, tree)


def make_tokenizer(model_cfg: tc.ModelConfig = VQ, normalizer: bool = True,
                   seed: int = 0) -> Tokenizer:
    cfg = tc.TokenizerConfig(model=model_cfg)
    model = steps.build_model(cfg.model, cfg.quantizer)
    x = jnp.asarray(np.random.default_rng(seed).normal(size=(2, 32, model_cfg.input_dim)),
                    jnp.float32)
    init = jax.jit(model.init)({"params": jax.random.key(seed)}, x)
    params = _noisy(init["params"], seed, 0.05)
    encoder = jax.jit(lambda v, x: model.apply(v, x, method=lambda m, x: m.encoder(x)))
    z = encoder({"params": params, "codebook": init["codebook"]}, x)
    codewords = np.asarray(z).reshape(-1, model_cfg.code_dim)[: model_cfg.num_codes]
    variables = {"params": params, "codebook": t2mgpt.seed_codebook(codewords)}
    rng = np.random.default_rng(seed + 1)
    norm = (Normalizer.create(rng.normal(size=model_cfg.input_dim),
                              rng.uniform(0.2, 2.0, size=model_cfg.input_dim))
            if normalizer else None)
    return Tokenizer(model, variables, norm, cfg)


def make_generator(cfg: gpt_lib.GPTConfig = GPT, seed: int = 1) -> Generator:
    model = gpt_lib.build_model(cfg)
    params = _noisy(gpt_lib.param_shapes(model), seed, 0.3)  # random everywhere, not the init
    return Generator(model, params, cfg)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "t2mgpt"
    tok, gen = make_tokenizer(), make_generator()
    config = t2mgpt.export(out, tok, gen)
    return out, tok, gen, config


def _features(shape, seed=0):
    return np.random.default_rng(seed).normal(size=shape).astype(np.float32)


def test_round_trip_same_codes_logits_stats_and_config(exported):
    out, tok, gen, config = exported
    assert sorted(p.name for p in out.iterdir()) == FILES
    back = t2mgpt.load_vqvae(out / "vqvae.pth", meta=out)
    assert back.config.model == tok.config.model
    x = _features((3, 48, 263))
    want = tok.encode_normalized(x)
    assert len(np.unique(want)) > 4  # a meaningful assignment
    np.testing.assert_array_equal(back.encode_normalized(x), want)
    np.testing.assert_allclose(back.decode_normalized(want), tok.decode_normalized(want),
                               atol=1e-6, rtol=0)
    np.testing.assert_array_equal(back.variables["codebook"]["quantizer"]["codewords"],
                                  tok.variables["codebook"]["quantizer"]["codewords"])
    mean, std = np.load(out / "mean.npy"), np.load(out / "std.npy")
    assert mean.dtype == std.dtype == np.float32 and mean.shape == std.shape == (263,)
    np.testing.assert_array_equal(mean, np.asarray(tok.normalizer.mean))
    np.testing.assert_array_equal(std, np.asarray(tok.normalizer.std))
    raw = x * std + mean
    np.testing.assert_array_equal(back.encode_raw(raw), want)

    g = t2mgpt.load_transformer(out / "trans.pth", n_head=GPT.n_head)
    assert g.config == GPT
    clip = _features((2, GPT.clip_dim), seed=4)
    for length in (GPT.block_size - 1, 3, 0):
        idx = np.random.default_rng(length).integers(0, GPT.num_codes + 2, size=(2, length))
        want_logits = np.asarray(gen.logits(clip, idx))
        assert float(np.abs(want_logits).max()) > 1.0  # decisive logits, not all near zero
        np.testing.assert_allclose(np.asarray(g.logits(clip, idx)), want_logits,
                                   atol=1e-6, rtol=0)

    on_disk = json.loads((out / "config.json").read_text())
    assert on_disk == json.loads(json.dumps(config))
    assert on_disk["vqvae"] == {
        "nb_code": 16, "code_dim": 8, "output_emb_width": 8, "down_t": 2, "stride_t": 2,
        "width": 16, "depth": 2, "dilation_growth_rate": 3, "activation": "relu", "norm": None,
    }
    assert on_disk["vqvae_args"] == {"dataname": "t2m", "quantizer": "ema_reset", "mu": 0.99}
    assert on_disk["transformer"] == {
        "num_vq": 16, "embed_dim": 32, "clip_dim": 512, "block_size": 9, "num_layers": 1,
        "n_head": 2, "drop_out_rate": 0.1, "fc_rate": 4,
    }
    assert "--nb-code 16" in on_disk["flags"] and "--n-head-gpt 2" in on_disk["flags"]
    assert on_disk["files"]["vqvae.pth"]["sha256"] == fileio.file_sha256(out / "vqvae.pth")
    assert on_disk["files"]["trans.pth"]["entries"] == len(t2mgpt.gpt_expected_shapes(GPT))


def test_strict_load_into_t2mgpt_modules_and_torch_parity(exported):
    out, tok, gen, config = exported
    sd = torch.load(out / "vqvae.pth", map_location="cpu", weights_only=True)
    assert list(sd) == ["net"]
    v = config["vqvae"]
    net = ref.HumanVQVAE(263, v["nb_code"], v["code_dim"], v["down_t"], v["stride_t"],
                         v["width"], v["depth"], v["dilation_growth_rate"])
    assert list(sd["net"]) == list(net.state_dict())  # T2M-GPT's own order too
    net.load_state_dict(sd["net"], strict=True)
    net.eval()
    x = _features((2, 48, 263), seed=7)
    with torch.no_grad():
        want = net.encode(torch.from_numpy(x)).numpy()
        rec = net.forward_decoder(torch.from_numpy(want)).numpy()
    np.testing.assert_array_equal(tok.encode_normalized(x), want)
    np.testing.assert_allclose(tok.decode_normalized(want), rec, atol=1e-5, rtol=0)

    sd = torch.load(out / "trans.pth", map_location="cpu", weights_only=True)
    assert list(sd) == ["trans"]
    t = config["transformer"]
    tnet = ref.Text2MotionTransformer(t["num_vq"], t["embed_dim"], t["clip_dim"], t["block_size"],
                                      t["num_layers"], t["n_head"], t["drop_out_rate"],
                                      t["fc_rate"])
    assert list(sd["trans"]) == list(tnet.state_dict())
    tnet.load_state_dict(sd["trans"], strict=True)
    tnet.eval()
    assert all(v.dtype == torch.float32 for v in sd["trans"].values())
    b, table = GPT.block_size, sd["trans"]["trans_base.pos_embedding.weight"]
    assert torch.equal(table, torch.zeros(b, GPT.embed_dim))  # unused by T2M-GPT: zeros
    tril = torch.tril(torch.ones(b, b)).view(1, 1, b, b)
    for half in ("trans_base", "trans_head"):
        assert torch.equal(sd["trans"][f"{half}.blocks.0.attn.mask"], tril)
    fresh = ref.Text2MotionTransformer(16, 32, 512, 9, 1, 2)  # torch's own sinusoid
    gap = (sd["trans"]["trans_base.pos_embed.embed"] - fresh.trans_base.pos_embed.embed).abs()
    assert float(gap.max()) < 1e-5
    clip = _features((3, GPT.clip_dim), seed=8)
    idx = np.random.default_rng(2).integers(0, GPT.num_codes, size=(3, 5))
    with torch.no_grad():
        want_logits = tnet(torch.from_numpy(idx), torch.from_numpy(clip)).numpy()
    np.testing.assert_allclose(np.asarray(gen.logits(clip, idx)), want_logits, atol=1e-5, rtol=0)


def test_state_dicts_invert_the_converters():
    tok, gen = make_tokenizer(seed=3), make_generator(seed=4)
    sd = t2mgpt.export_vq_state_dict(tok)
    assert all(a.flags.c_contiguous and a.dtype == np.float32 for a in sd.values())
    converted, cfg = t2mgpt.convert_vq_state_dict(sd)
    assert cfg == tok.config.model
    jax.tree.map(np.testing.assert_array_equal, converted["params"], tok.variables["params"])
    gsd = t2mgpt.export_gpt_state_dict(gen)
    params, gcfg = t2mgpt.convert_gpt_state_dict(gsd, n_head=GPT.n_head)
    assert gcfg == GPT
    jax.tree.map(np.testing.assert_array_equal, params, gen.params)


def test_load_export_reads_activation_growth_and_heads(tmp_path):
    cfg = dataclasses.replace(VQ, activation="gelu", dilation_growth=2, stride_t=2, down_t=1)
    tok = make_tokenizer(cfg, seed=5)
    gcfg = dataclasses.replace(GPT, n_head=8, dropout=0.2, clip_dim=16, fc_rate=2)
    gen = make_generator(gcfg, seed=6)
    config = t2mgpt.export(tmp_path / "out", tok, gen)
    assert config["vqvae"]["activation"] == "gelu" and config["vqvae"]["dilation_growth_rate"] == 2
    back, g = t2mgpt.load_export(tmp_path / "out")
    assert back.config.model == cfg and g.config == gcfg
    x = _features((2, 24, 263), seed=2)
    np.testing.assert_array_equal(back.encode_normalized(x), tok.encode_normalized(x))
    np.testing.assert_array_equal(np.asarray(back.normalizer.std), np.asarray(tok.normalizer.std))
    clip, idx = _features((2, 16), seed=3), np.array([[1, 2, 3], [4, 5, 16]])
    np.testing.assert_allclose(np.asarray(g.logits(clip, idx)), np.asarray(gen.logits(clip, idx)),
                               atol=1e-6, rtol=0)
    # an exported folder is a valid --tokenizer / --generator for the stage
    assert export_stage.load_tokenizer_from(tmp_path / "out")[1] == "export"
    assert export_stage.load_generator_from(tmp_path / "out")[0].config == gcfg


def test_clear_errors_before_anything_is_written(tmp_path, monkeypatch):
    out = tmp_path / "out"
    with pytest.raises(DataError, match="no normalisation statistics"):
        t2mgpt.export(out, make_tokenizer(normalizer=False))
    assert not out.exists()
    tok = make_tokenizer()
    with pytest.raises(ConfigError, match="32 codes and the tokenizer has 16"):
        t2mgpt.export(out, tok, make_generator(dataclasses.replace(GPT, num_codes=32)))
    fresh = dataclasses.replace(tok, variables={
        "params": tok.variables["params"],
        "codebook": {"quantizer": {**tok.variables["codebook"]["quantizer"],
                                   "initialized": jnp.zeros((), bool)}}})
    with pytest.raises(DataError, match="never initialised"):
        t2mgpt.export(out, fresh)
    wrong = dataclasses.replace(tok, config=tc.TokenizerConfig(
        model=dataclasses.replace(VQ, width=24)))
    with pytest.raises(DataError, match="T2M-GPT expects"):
        t2mgpt.export(out, wrong)
    with pytest.raises(DataError, match="--tokenizer .*not found"):
        export_stage.export_t2mgpt(out, tmp_path / "nowhere")
    assert not out.exists()
    monkeypatch.setitem(sys.modules, "torch", None)  # any torch import now fails
    with pytest.raises(DataError, match=r"pip install 'bmocap_jax\[torch\]'"):
        t2mgpt.export(out, tok)
    assert not out.exists()


def test_atomic_writes_keep_other_files_and_drop_a_stale_transformer(tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    tok, gen = make_tokenizer(), make_generator()
    t2mgpt.export(out, tok, gen)
    assert sorted(p.name for p in out.iterdir()) == sorted(FILES + ["notes.txt"])
    config = t2mgpt.export(out, tok)  # again, without a generator: the old trans.pth is stale
    assert "transformer" not in config and "trans.pth" not in config["files"]
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "mean.npy", "notes.txt",
                                                     "std.npy", "vqvae.pth"]
    assert (out / "notes.txt").read_text() == "mine"

    real_save = torch.save

    def broken_save(obj, path, *a, **k):  # writes part of the file, then fails
        Path(path).write_bytes(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        t2mgpt.export(out, tok, gen)
    monkeypatch.setattr(torch, "save", real_save)
    names = sorted(p.name for p in out.iterdir())
    assert not [n for n in names if n.startswith(".") or n.endswith(".tmp")]  # no temporaries
    assert "config.json" not in names and "trans.pth" not in names  # incomplete: no config.json
    assert t2mgpt.load_vqvae(out / "vqvae.pth").config.model == VQ  # the old file is intact


def test_stage_refuses_a_generator_of_another_tokenizer(tmp_path, monkeypatch):
    tok, gen = make_tokenizer(), make_generator()
    gen.meta["tokenizer_hash"] = "0" * 64
    monkeypatch.setattr(export_stage, "load_tokenizer_from", lambda p: (tok, "workdir"))
    monkeypatch.setattr(export_stage, "load_generator_from", lambda p, n=None: (gen, "workdir"))
    with pytest.raises(DataError, match="trained on tokens of tokenizer 000000000000"):
        export_stage.export_t2mgpt(tmp_path / "out", "tok", "gen")
    assert not (tmp_path / "out").exists()


def test_cli_on_a_tokenizer_workdir(tmp_path, capsys):
    from bmocap_jax.cli.main import main
    from bmocap_jax.data import toy
    from bmocap_jax.stages import tokenizer as driver
    from tests.tokenizer.test_training import TINY

    root = tmp_path / "toy"
    toy.write_toy_dataset(root, clips=6, seed=0, progress=False)
    cfg = tc.get_config("cpu_small", TINY + ["run.steps=2", "data.ratio=1:0"])
    driver.train(cfg, tmp_path / "work", root, progress=False)
    trained = driver.load_tokenizer(tmp_path / "work")
    gcfg = dataclasses.replace(GPT, num_codes=cfg.model.num_codes)
    t2mgpt.export(tmp_path / "gen", trained, make_generator(gcfg))  # a generator to pass in

    out = tmp_path / "exported"
    status = main(["export-t2mgpt", "--tokenizer", str(tmp_path / "work"),
                   "--generator", str(tmp_path / "gen" / "trans.pth"), "--n-head", "2",
                   "--out", str(out)])
    printed = capsys.readouterr().out
    assert status == 0 and "vqvae.pth: K 32" in printed and "trans.pth: K 32" in printed
    assert "--nb-code 32" in printed
    assert sorted(p.name for p in out.iterdir()) == FILES
    config = json.loads((out / "config.json").read_text())
    assert config["sources"]["tokenizer"]["kind"] == "workdir"
    assert config["sources"]["generator"]["kind"] == "pth"
    back, g = t2mgpt.load_export(out)
    x = _features((2, 32, 263), seed=1)
    np.testing.assert_array_equal(back.encode_normalized(x), trained.encode_normalized(x))
    np.testing.assert_array_equal(np.load(out / "mean.npy"), np.asarray(trained.normalizer.mean))
    assert g.config.num_codes == 32 and g.config.n_head == 2

    status = main(["export-t2mgpt", "--tokenizer", str(tmp_path / "missing"),
                   "--out", str(tmp_path / "x")])
    assert status == 2 and "not found" in capsys.readouterr().err
