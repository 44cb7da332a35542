"""Generator training on the embedded dataset: resume, fine-tuning across tokenizers, bad input."""

from __future__ import annotations

import json
import shutil

import chex
import numpy as np
import pytest

from bmocap_jax.cli.main import main as cli_main
from bmocap_jax.configs import generator as gc
from bmocap_jax.configs import tokenizer as tc
from bmocap_jax.data import pipelines, toy
from bmocap_jax.errors import BmocapError
from bmocap_jax.generator.text import HashedTextEncoder
from bmocap_jax.infra.logging import read_jsonl
from bmocap_jax.stages import generator as driver
from bmocap_jax.stages import text_features
from bmocap_jax.stages import tokenizer as tok

TOKENIZER = [
    "model.width=16",
    "model.code_dim=8",
    "model.depth=1",
    "data.batch_size=4",
    "data.window=32",
    "run.log_every=2",
    "run.checkpoint_every=4",
    "optim.warmup_steps=2",
    "run.steps=4",
    "data.ratio=1:0",
]
GENERATOR = [
    "model.embed_dim=32",
    "model.num_layers=1",
    "model.n_head=2",
    "data.batch_size=4",
    "run.log_every=2",
    "run.checkpoint_every=3",
    "run.steps=6",
    "optim.milestones=[]",
]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("gen")
    data = root / "toy"
    toy.write_toy_dataset(data, clips=24, seed=0, progress=False)
    work = root / "tok_k32"
    cfg_k32 = tc.get_config("cpu_small", TOKENIZER + ["model.num_codes=32"])
    tok.train(cfg_k32, work, data, progress=False)
    folders = {"k32": root / "tokens_k32", "k48": root / "tokens_k48"}
    tok.tokenize_dataset(tok.load_tokenizer(work), data, folders["k32"], progress=False)
    # the same codes as if from a 48-code tokenizer (another hash): what the generator stage sees
    shutil.copytree(folders["k32"], folders["k48"])
    index = json.loads((folders["k48"] / "tokens.json").read_text())
    index.update(num_codes=48, tokenizer_hash="4" * 64)
    (folders["k48"] / "tokens.json").write_text(json.dumps(index))
    feats = root / "text"
    text_features.write_text_features(data, feats, HashedTextEncoder(), progress=False)
    return {"root": root, "data": data, "tokens": folders, "features": feats}


def cfg(k: int, extra=()):
    return gc.get_config("cpu_small", GENERATOR + [f"model.num_codes={k}", *extra])


def test_batches_follow_the_token_folder(setup):
    ds, index, _ = driver.training_batches(setup["tokens"]["k32"], setup["features"], cfg(32))
    batch = next(pipelines.iterate(ds))
    assert batch["tokens"].shape == (4, 51) and batch["text_feature"].shape == (4, 512)
    for row, n in zip(batch["tokens"], batch["length"]):
        assert (
            row[n] == 32 and (row[n + 1 :] == 33).all() and (row[:n] < 32).all()
        )  # tokens, END, PAD
    assert index["num_codes"] == 32


def test_resume_is_bit_identical_and_logs_continue(setup, tmp_path):
    c = cfg(32)
    straight = driver.train(
        c, tmp_path / "straight", setup["tokens"]["k32"], setup["features"], progress=False
    )
    driver.train(
        c,
        tmp_path / "split",
        setup["tokens"]["k32"],
        setup["features"],
        progress=False,
        max_steps=3,
    )
    resumed = driver.train(
        c, tmp_path / "split", setup["tokens"]["k32"], setup["features"], progress=False
    )
    assert resumed["resumed_from"].endswith("step 3")
    a, b = driver.load_generator(tmp_path / "straight"), driver.load_generator(tmp_path / "split")
    chex.assert_trees_all_equal(a.params, b.params)
    assert straight["last"]["loss"] == resumed["last"]["loss"]
    assert [r["step"] for r in read_jsonl(tmp_path / "split" / driver.LOG)] == [
        2,
        3,
        4,
        6,
    ]  # 3: where part 1 ended
    assert a.meta["tokenizer_hash"] == straight["tokenizer_hash"]
    run = json.loads((tmp_path / "split" / "run.json").read_text())["config"]
    assert run["text_encoder"] == HashedTextEncoder().fingerprint  # which encoder made its features
    # the same workdir with another K, or with another tokenizer's tokens of the same K, is refused
    with pytest.raises(BmocapError, match="num_codes: 32 != 48"):
        driver.train(
            cfg(48),
            tmp_path / "straight",
            setup["tokens"]["k48"],
            setup["features"],
            progress=False,
        )
    other = tmp_path / "other_tokens"
    shutil.copytree(setup["tokens"]["k32"], other)
    index = json.loads((other / "tokens.json").read_text())
    (other / "tokens.json").write_text(json.dumps({**index, "tokenizer_hash": "0" * 64}))
    with pytest.raises(BmocapError, match="another tokenizer"):
        driver.train(c, tmp_path / "straight", other, setup["features"], progress=False)


def test_fine_tune_across_codebook_sizes(setup, tmp_path):
    base = tmp_path / "base"
    driver.train(cfg(32), base, setup["tokens"]["k32"], setup["features"], progress=False)
    pre = driver.load_generator(base)
    params, how = driver.pretrained_params(pre, cfg(48, ["init.token_rows=keep"]), False, "base")
    assert how == "token rows keep: K 32 -> 48"
    emb, old = (
        params["trans_base"]["tok_emb"]["embedding"],
        pre.params["trans_base"]["tok_emb"]["embedding"],
    )
    np.testing.assert_array_equal(emb[:32], old[:32])
    np.testing.assert_array_equal(emb[48:], old[32:])  # END and PAD moved to K and K + 1
    chex.assert_trees_all_equal(params["trans_head"]["ln_f"], pre.params["trans_head"]["ln_f"])
    same, how = driver.pretrained_params(pre, cfg(32), True, "base")
    assert how.startswith("strict") and same is pre.params
    out = driver.train(
        cfg(48, ["run.steps=2"]),
        tmp_path / "ft",
        setup["tokens"]["k48"],
        setup["features"],
        init_from=base,
        progress=False,
    )
    assert "reinit" in out["resumed_from"] and "K 32 -> 48" in out["resumed_from"]
    # another width cannot load strictly
    with pytest.raises(BmocapError, match="does not fit"):
        driver.train(
            cfg(48, ["model.embed_dim=64"]),
            tmp_path / "bad",
            setup["tokens"]["k48"],
            setup["features"],
            init_from=base,
            progress=False,
        )


def test_bad_inputs_are_refused(setup, tmp_path):
    with pytest.raises(BmocapError, match="K = 32"):
        driver.train(
            cfg(48), tmp_path / "w", setup["tokens"]["k32"], setup["features"], progress=False
        )
    with pytest.raises(BmocapError):
        driver.train(
            cfg(32),
            tmp_path / "w2",
            setup["tokens"]["k32"],
            tmp_path / "no_features",
            progress=False,
        )


def test_cli_train_takes_k_from_the_tokens(setup, tmp_path, capsys):
    args = [
        "generator",
        "train",
        "--tokens",
        str(setup["tokens"]["k48"]),
        "--text-features",
        str(setup["features"]),
        "--workdir",
        str(tmp_path / "cli"),
    ] + sum((["--set", o] for o in GENERATOR + ["run.steps=2"]), [])
    assert cli_main(args) == 0
    assert "trained to step 2" in capsys.readouterr().out
    assert driver.load_generator(tmp_path / "cli").config.num_codes == 48
    assert cli_main(args) == 2  # the workdir holds a run: --resume needed
