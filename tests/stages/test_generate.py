"""`bmocap generate` on the embedded dataset: outputs, greedy and seeded sampling, batched decode,
refused tokenizers and text encoders, the command."""

from __future__ import annotations

import dataclasses
import json
import shutil

import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax.cli.main import main as cli_main
from bmocap_jax.configs import generator as gc
from bmocap_jax.configs import tokenizer as tc
from bmocap_jax.data import bvh, toy
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.errors import BmocapError, ConfigError, DataError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.generator.text import HashedTextEncoder
from bmocap_jax.stages import generate as driver
from bmocap_jax.stages import generator as gen_stage
from bmocap_jax.stages import text_features
from bmocap_jax.stages import tokenizer as tok_stage
from tests.stages.test_generator import GENERATOR, TOKENIZER

PROMPTS = ["a person jumps and spins", "a person walks forward"]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("generate")
    data = root / "toy"
    toy.write_toy_dataset(data, clips=24, seed=0, progress=False)
    tok_dir = root / "tok"
    tok_cfg = tc.get_config("cpu_small", TOKENIZER + ["model.num_codes=32"])
    tok_stage.train(tok_cfg, tok_dir, data, progress=False)
    tokenizer = tok_stage.load_tokenizer(tok_dir)
    tok_stage.tokenize_dataset(tokenizer, data, root / "tokens", progress=False)
    text_features.write_text_features(data, root / "text", HashedTextEncoder(), progress=False)
    gen_dir = root / "gen"
    gen_cfg = gc.get_config("cpu_small", GENERATOR + ["model.num_codes=32", "run.steps=2"])
    gen_stage.train(gen_cfg, gen_dir, root / "tokens", root / "text", progress=False)
    generator = driver.load_generator_source(gen_dir)
    encoder, info = driver.resolve_text_encoder(generator)
    return {
        "root": root,
        "tok_dir": tok_dir,
        "gen_dir": gen_dir,
        "tokenizer": tokenizer,
        "generator": generator,
        "encoder": encoder,
        "info": info,
    }


def run(setup, out, prompts=PROMPTS, n=2, seed=0, greedy=False, **kw):
    kw = {"bvh_files": False, "gifs": False, **kw}
    return driver.generate(
        setup["generator"], setup["tokenizer"], setup["encoder"], prompts, n, seed, greedy, out,
        **kw,
    )


def test_outputs_have_consistent_shapes(setup, tmp_path):
    assert setup["info"]["kind"] == "hashed" and setup["info"]["checked"]
    out = tmp_path / "out"
    summary = run(setup, out, bvh_files=True, gifs=True, gif_stride=8)
    assert json.loads((out / driver.SAMPLES_FILE).read_text()) == json.loads(
        json.dumps(summary)
    )
    samples = summary["samples"]
    assert [(s["prompt_index"], s["sample"]) for s in samples] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert layout.read_split(out, "all") == [s["id"] for s in samples]
    for s in samples:
        frames = s["frames"]
        assert frames == 4 * s["num_tokens"] == 4 * len(s["tokens"]) and s["seed"] == 0
        assert all(0 <= t < 32 for t in s["tokens"])
        assert layout.load_features(out, s["id"]).shape == (frames, 263)
        joints = layout.load_joints(out, s["id"])
        assert joints.shape == (frames, 22, 3) and np.isfinite(joints).all()
        assert layout.read_captions(out / "texts" / f"{s['id']}.txt")[0].text == s["prompt"]
        assert bvh.read_bvh(out / s["files"]["bvh"]).num_frames == frames
        assert (out / s["files"]["gif"]).stat().st_size > 0
    assert summary["tokenizer_hash"] == setup["generator"].meta["tokenizer_hash"]
    with pytest.raises(ConfigError, match="exists"):  # no silent overwrite
        run(setup, out)


def test_greedy_is_deterministic_and_same_for_repeated_prompts(setup, tmp_path):
    prompts = [PROMPTS[0], PROMPTS[0]]
    a = run(setup, tmp_path / "a", prompts, n=2, seed=None, greedy=True)
    b = run(setup, tmp_path / "b", prompts, n=2, seed=None, greedy=True)
    tokens = [s["tokens"] for s in a["samples"]]
    assert tokens == [s["tokens"] for s in b["samples"]]
    assert all(t == tokens[0] for t in tokens) and a["samples"][0]["seed"] is None
    first = layout.load_joints(tmp_path / "a", "000_000")
    for s in a["samples"][1:]:  # same tokens; the decoded rows agree to float32 rounding (an
        # AMD EPYC's XLA code differs by 1 ulp between rows of one batch, an Intel Xeon's not)
        np.testing.assert_allclose(layout.load_joints(tmp_path / "a", s["id"]), first,
                                   rtol=0, atol=1e-6)


def test_seeded_sampling_is_reproducible_and_independent_of_n(setup, tmp_path):
    gen, feats = setup["generator"], setup["encoder"].encode(PROMPTS)
    t2, l2, _ = driver.sample_tokens(gen, feats, 2, 7, False)
    again, _, _ = driver.sample_tokens(gen, feats, 2, 7, False)
    t4, l4, _ = driver.sample_tokens(gen, feats, 4, 7, False)
    other, _, _ = driver.sample_tokens(gen, feats, 2, 8, False)
    np.testing.assert_array_equal(t2, again)
    np.testing.assert_array_equal(t2, t4[:4])  # rows s * P + p: samples 0, 1 of both prompts
    np.testing.assert_array_equal(l2, l4[:4])
    assert not np.array_equal(t2, other)
    assert len({tuple(r[:n]) for r, n in zip(t4, l4)}) > 1  # the samples differ
    # through the whole stage: sample i of a prompt is the same with n = 2 and n = 4
    a = run(setup, tmp_path / "n2", n=2, seed=7)
    b = run(setup, tmp_path / "n4", n=4, seed=7)
    by_id = {s["id"]: s["tokens"] for s in b["samples"]}
    assert all(by_id[s["id"]] == s["tokens"] for s in a["samples"])
    np.testing.assert_allclose(  # same tokens; decoded in batches of 4 and 8 rows
        layout.load_features(tmp_path / "n2", "001_001"),
        layout.load_features(tmp_path / "n4", "001_001"), rtol=0, atol=1e-5,
    )


def test_batched_decode_matches_each_sample_alone(setup):
    tokenizer = setup["tokenizer"]
    tokens, lengths, _ = driver.sample_tokens(
        setup["generator"], setup["encoder"].encode(PROMPTS), 2, 3, False
    )
    feats, joints, mask = driver.decode_tokens(tokenizer, tokens, lengths)
    assert feats.shape[:2] == joints.shape[:2] == mask.shape == (4, 4 * tokens.shape[1])
    for row, n in enumerate(lengths):
        alone = tokenizer.denormalize(tokenizer.decode_normalized(tokens[row, :n]))
        np.testing.assert_allclose(feats[row, : 4 * n], alone, atol=1e-4)
        np.testing.assert_allclose(
            joints[row, : 4 * n], np.asarray(codec.decode(jnp.asarray(alone))), atol=1e-4
        )
        assert mask[row, : 4 * n].all() and not mask[row, 4 * n :].any()
        assert (joints[row, 4 * n :] == 0).all()


def test_wrong_tokenizer_or_encoder_is_refused(setup, tmp_path):
    gen, tokenizer = setup["generator"], setup["tokenizer"]
    variables = {
        **tokenizer.variables,
        "codebook": {
            "quantizer": {
                **tokenizer.variables["codebook"]["quantizer"],
                "codewords": tokenizer.variables["codebook"]["quantizer"]["codewords"] + 1.0,
            }
        },
    }
    other = dataclasses.replace(tokenizer, variables=variables)
    other_hash = tok_stage.tokenizer_hash(other)
    with pytest.raises(DataError) as err:
        run({**setup, "tokenizer": other}, tmp_path / "x")
    assert gen.meta["tokenizer_hash"] in str(err.value) and other_hash in str(err.value)
    wide = dataclasses.replace(gen, config=dataclasses.replace(gen.config, num_codes=48))
    with pytest.raises(DataError, match="K = 48 .* K = 32"):
        driver.check_tokenizer(wide, tokenizer)
    assert not (tmp_path / "x").exists()
    # a generator trained on other text features: the error says which
    work = tmp_path / "gen"
    shutil.copytree(setup["gen_dir"], work)
    meta = json.loads((work / "run.json").read_text())
    meta["config"]["text_encoder"] = "f" * 64
    (work / "run.json").write_text(json.dumps(meta))
    moved = driver.load_generator_source(work)
    with pytest.raises(DataError, match="trained with text features of .*ffffffffffff"):
        driver.resolve_text_encoder(moved, "hashed")
    with pytest.raises(ConfigError, match="trained with text features of .*ffffffffffff"):
        driver.resolve_text_encoder(moved)  # no encoder given and none to rebuild
    with pytest.raises(BmocapError, match="CLIP"):
        driver.resolve_text_encoder(gen, "clip")  # no weights


def test_cli(setup, tmp_path, capsys):
    args = [
        "generate",
        "--workdir", str(setup["gen_dir"]),
        "--tokenizer", str(setup["tok_dir"]),
        "--text", PROMPTS[0],
        "--text", PROMPTS[1],
        "--n", "2",
        "--no-gif",
        "--no-progress",
        "--out", str(tmp_path / "out"),
    ]
    assert cli_main(args) == 0
    assert "wrote 4 samples (2 prompts x 2, seed 0)" in capsys.readouterr().out
    summary = json.loads((tmp_path / "out" / driver.SAMPLES_FILE).read_text())
    assert [s["id"] for s in summary["samples"]] == ["000_000", "000_001", "001_000", "001_001"]
    assert (tmp_path / "out" / "bvh" / "000_000.bvh").is_file()
    missing = tmp_path / "nowhere"
    assert cli_main(["generate", "--workdir", str(missing), *args[3:]]) == 2
    err = capsys.readouterr().err
    assert f"{missing}: does not exist" in err and "generator workdir" in err


class StubEvaluator:
    """Fixed random maps: a text is the mean of its words' vectors, a motion the mean of its
    rows projected (enough to run the protocol without training an evaluator)."""

    def __init__(self, vocab):
        r = np.random.default_rng(0)
        self.vocab, self.mean, self.std = vocab, None, None
        self.max_text_len, self.max_motion_length = 20, 196
        self.words = r.normal(size=(len(vocab.words), 16)).astype(np.float32)
        self.proj = r.normal(size=(263, 16)).astype(np.float32)

    def embed_text_ids(self, word_ids, pos_ids, sent_len):
        return np.stack([self.words[w[: int(n)]].mean(0) for w, n in zip(word_ids, sent_len)])

    def embed_motion_batch_normalized(self, motion, lengths):
        return np.stack([m[: max(int(n), 1)].mean(0) @ self.proj for m, n in zip(motion, lengths)])


def test_generation_benchmark_generates_anew_each_repeat(setup, monkeypatch):
    from bmocap_jax.data import text_motion as tm

    data = setup["root"] / "toy"
    clips = layout.load_split(data, "all", captions=True).clips
    evaluator = StubEvaluator(tm.build_vocabulary(c for clip in clips for c in clip.captions))
    seeds = []
    real = driver.sample_tokens

    def spy(generator, feats, n, seed, greedy):
        seeds.append((len(feats), seed, greedy))
        return real(generator, feats, n, seed, greedy)

    monkeypatch.setattr(driver, "sample_tokens", spy)
    args = (setup["generator"], setup["tokenizer"], setup["encoder"], evaluator, data, "all")
    res = driver.evaluate_generator(*args, repeats=2, seed=0, mm_samples=10, batch_size=8)
    items = res["protocol"]["items"]
    # 10 MultiModality draws, then one categorical draw of every item per repeat, each with its
    # own key
    assert [s[0] for s in seeds] == [items] * 12 and not any(s[2] for s in seeds)
    assert len({s[1] for s in seeds}) == 12
    wanted = {"fid", "r_precision_top1", "r_precision_top3", "mm_dist", "diversity"}
    wanted.add("multimodality")
    assert wanted <= set(res["pred"])
    assert len(res["pred"]["fid"]["values"]) == 2 and res["generator"]["items"] == items


# --------------------------------------------------------------------------------------------
# Continuation (stages/continuation.py, `bmocap continue`)


def _toy_clip(setup):
    data = setup["root"] / "toy"
    clip_id = layout.read_split(data, "all")[0]
    return data / layout.FEATURES_DIR / f"{clip_id}.npy", layout.load_features(data, clip_id)


def test_continuation_keeps_the_real_prefix_and_continues_its_codes(setup, tmp_path):
    from bmocap_jax.stages import continuation as cont

    path, real = _toy_clip(setup)
    tok = setup["tokenizer"]
    args = (setup["generator"], tok, setup["encoder"], path, 8)
    summary = cont.continue_motion(*args, n=2, seed=3, out=tmp_path / "c", gifs=False)
    codes = np.asarray(tok.encode_raw(real[None, :8]))[0]
    assert summary["prefix_tokens"] == codes.tolist()
    assert summary["text_source"] == "the clip's first caption" and summary["text"]
    jumps = []
    for s in summary["samples"]:
        feats = layout.load_features(tmp_path / "c", s["id"])
        joints = np.load(tmp_path / "c" / layout.JOINTS_DIR / f"{s['id']}.npy")
        np.testing.assert_array_equal(feats[:8], real[:8])  # the real prefix, exactly
        assert s["tokens"][:2] == codes.tolist()
        assert len(feats) == max(4 * len(s["tokens"]), 8) == s["frames"]
        # the continuation is the decode of prefix codes + new codes, past the prefix
        whole = tok.decode_raw(np.asarray(s["tokens"])[None])[0]
        np.testing.assert_allclose(feats[8:], whole[8 : len(feats)], atol=1e-5)
        # seam jump, recomputed from the written joints: |v(8) - v(7)| in m/s
        v = np.diff(joints.astype(np.float64), axis=0) * 20.0
        if len(joints) > 8:
            want = np.linalg.norm(v[7] - v[6], axis=-1).mean()
            assert s["seam_jump_m_s"] == pytest.approx(want, rel=1e-5)
        jumps.append(s["seam_jump_m_s"])
    again = cont.continue_motion(
        *args, n=2, seed=3, out=tmp_path / "c2", gifs=False, bvh_files=False
    )
    assert [s["tokens"] for s in again["samples"]] == [s["tokens"] for s in summary["samples"]]
    rj = np.asarray(codec.decode(jnp.asarray(real)), np.float64)
    vr = np.diff(rj, axis=0) * 20.0
    assert summary["real_seam_jump_m_s"] == pytest.approx(
        np.linalg.norm(vr[7] - vr[6], axis=-1).mean(), rel=1e-5
    )


def test_continuation_refuses_bad_prefixes_and_files(setup, tmp_path):
    from bmocap_jax.stages import continuation as cont

    path, real = _toy_clip(setup)
    args = (setup["generator"], setup["tokenizer"], setup["encoder"])
    with pytest.raises(ConfigError, match="multiple of the tokenizer's 4 frames.*try 4 or 8"):
        cont.continue_motion(*args, path, 6, out=tmp_path / "a")
    block = setup["generator"].config.block_size
    with pytest.raises(ConfigError, match="leave room"):
        cont.continue_motion(*args, path, 4 * (block - 1), out=tmp_path / "a")
    short = tmp_path / "short.npy"
    np.save(short, real[:4])
    with pytest.raises(DataError, match="short.npy: 4 frames, shorter than the 8-frame prefix"):
        cont.continue_motion(*args, short, 8, out=tmp_path / "a")
    bad = tmp_path / "bad.npy"
    np.save(bad, real[:, :200])
    with pytest.raises(DataError, match=r"bad.npy: shape \(\d+, 200\), expected \(T, 263\)"):
        cont.continue_motion(*args, bad, 8, out=tmp_path / "a")
    assert not (tmp_path / "a").exists()


def test_continuation_benchmark_and_cli(setup, tmp_path, capsys):
    from bmocap_jax.data import text_motion as tm
    from bmocap_jax.stages import continuation as cont

    data = setup["root"] / "toy"
    clips = layout.load_split(data, "all", captions=True).clips
    evaluator = StubEvaluator(tm.build_vocabulary(c for clip in clips for c in clip.captions))
    args = (setup["generator"], setup["tokenizer"], setup["encoder"], evaluator, data, 8, "all")
    res = cont.evaluate_continuation(*args, repeats=2, seed=0, batch_size=8)
    seam, items = res["seam"], res["continuation"]["items"]
    assert seam["samples"] == 2 * items and len(res["pred"]["fid"]["values"]) == 2
    assert np.isfinite(seam["real_jump_m_s"]) and seam["real_jump_m_s"] > 0
    assert {"fid", "r_precision_top1", "diversity"} <= set(res["pred"])
    path, _ = _toy_clip(setup)
    base = ["continue", "--workdir", str(setup["gen_dir"]), "--tokenizer", str(setup["tok_dir"])]
    out = tmp_path / "cli"
    argv = [*base, "--motion", str(path), "--prefix-frames", "8", "--greedy", "--no-gif"]
    assert cli_main([*argv, "--text", "a person waves", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "continued 8 of" in said and "'a person waves' (given)" in said
    assert json.loads((out / cont.SUMMARY_FILE).read_text())["greedy"] is True
    assert cli_main([*base, "--data", str(data), "--prefix-frames", "8", "--out", "x.json"]) == 2
    assert "needs --evaluator" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# Validation during training: the best-FID checkpoint


def test_training_keeps_the_best_fid_checkpoint_across_a_resume(setup, tmp_path):
    import jax

    from bmocap_jax.data import text_motion as tm
    from bmocap_jax.infra.logging import read_jsonl

    root, data = setup["root"], setup["root"] / "toy"
    clips = layout.load_split(data, "all", captions=True).clips
    evaluator = StubEvaluator(tm.build_vocabulary(c for clip in clips for c in clip.captions))
    real = driver.fid_validation(
        setup["tokenizer"], setup["encoder"], evaluator, data, "all", batch_size=8
    )
    scripted, seen = iter([3.0, 1.0, 2.0]), []

    def validate(generator):
        metrics = real(generator)
        seen.append(metrics)
        return {**metrics, "fid": next(scripted)}

    cfg = gc.get_config(
        "cpu_small",
        GENERATOR + ["model.num_codes=32", "run.eval_every=2", "run.checkpoint_every=2"],
    )
    wd = tmp_path / "gen"
    args = (cfg, wd, root / "tokens", root / "text")
    gen_stage.train(*args, validate=validate, progress=False, max_steps=4)
    out = gen_stage.train(*args, validate=validate, progress=False)  # resumes at 4, ends at 6
    assert out["best_fid"] == {"fid": 1.0, "step": 4}
    records = [r for r in read_jsonl(wd / gen_stage.LOG) if "val_fid" in r]
    assert [(r["step"], r["val_fid"], r["best_step"]) for r in records] == [
        (2, 3.0, 2), (4, 1.0, 4), (6, 2.0, 4)
    ]
    best = gen_stage.load_generator(wd, checkpoint="best_fid")
    assert best.meta["checkpoint"] == "best_fid (step 4)"
    assert best.meta["validation"]["fid"] == 1.0
    at4 = gen_stage.load_generator(wd, step=4)
    jax.tree.map(np.testing.assert_array_equal, best.params, at4.params)
    # the real validation: greedy generations of the split, so the same params give the same
    # numbers, and they are finite protocol metrics
    assert set(seen[0]) == set(driver.VALIDATION_METRICS)
    assert all(np.isfinite(v) for v in seen[0].values())
    assert real(best) == real(at4)
    with pytest.raises(ConfigError, match="picks a checkpoint of a generator workdir"):
        driver.load_generator_source(root / "missing.pth", checkpoint="best_fid")
    with pytest.raises(DataError, match="generator \\(best_fid\\)"):
        gen_stage.load_generator(setup["gen_dir"], checkpoint="best_fid")
    fewer = gc.get_config("cpu_small", GENERATOR + ["model.num_codes=32", "run.steps=3"])
    with pytest.raises(ConfigError, match="run.steps .--steps. 3 is below step 6"):
        gen_stage.train(fewer, wd, root / "tokens", root / "text", progress=False)
    with pytest.raises(DataError, match="tokenizer workdir, not a generator run"):
        gen_stage.train(cfg, setup["tok_dir"], root / "tokens", root / "text", progress=False)


def test_evaluations_say_which_clips_they_left_out(setup, capsys):
    """A split naming a missing clip: the tokenizer's MPJPE evaluation and the continuation
    benchmark go on without it, say so on stderr and list it in their results."""
    from bmocap_jax.data import text_motion as tm
    from bmocap_jax.stages import continuation as cont

    data = setup["root"] / "toy"
    ids = layout.read_split(data, "all")
    layout.write_split(data, "with_ghost", [*ids, "ghost"])
    res = tok_stage.evaluate(setup["tokenizer"], data, "with_ghost")
    assert res["clips"] == len(ids)
    assert [s["id"] for s in res["data"]["skipped"]] == ["ghost"]
    assert f"{data} [with_ghost]: skipped 1 of {len(ids) + 1} listed clips" in (
        capsys.readouterr().err
    )
    clips = layout.load_split(data, "all", captions=True).clips
    evaluator = StubEvaluator(tm.build_vocabulary(c for clip in clips for c in clip.captions))
    args = (setup["generator"], setup["tokenizer"], setup["encoder"], evaluator, data, 8)
    res = cont.evaluate_continuation(*args, "with_ghost", repeats=1, batch_size=8)
    assert [s["id"] for s in res["data"]["skipped"]] == ["ghost"]
    assert "skipped 1 of" in capsys.readouterr().err
