"""Tokenizer evaluation: MPJPE and code use against hand computations, and the CLI end to end."""

import json

import numpy as np
import pytest

from bmocap_jax.cli.main import main
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import toy
from bmocap_jax.stages import tokenizer as driver


class ShiftedRoot:
    """A stand-in tokenizer whose reconstruction raises the root height by `delta` metres."""

    downsampling = 4
    num_codes = 8

    def __init__(self, delta):
        self.delta = delta

    def reconstruct_raw(self, features, mask):
        out = np.array(features, copy=True)
        out[..., 3] += self.delta
        codes = np.tile(np.arange(features.shape[1] // 4) % 4, (features.shape[0], 1))
        return out, codes


def test_mpjpe_utilization_and_groups_by_hand(toy_root):
    result = driver.evaluate(ShiftedRoot(0.022), toy_root, "all", batch_size=4)
    # only the root joint moves (ric heights are absolute), so MPJPE = 22 mm / 22 joints
    assert result["mpjpe_mm"] == pytest.approx(1.0, rel=1e-4)
    groups = layout.read_groups(toy_root)
    assert set(result["mpjpe_mm_by_group"]) == set(groups.values())
    assert all(v == pytest.approx(1.0, rel=1e-4) for v in result["mpjpe_mm_by_group"].values())
    assert result["utilization"] == pytest.approx(4 / 8)  # codes 0..3 used
    assert result["perplexity"] == pytest.approx(4.0, rel=0.02)
    clips = layout.load_split(toy_root, "all").clips
    assert result["clips"] == len(clips)
    assert result["frames"] == sum((c.num_frames // 4) * 4 for c in clips)


def test_cli_train_eval_encode_decode_tokenize(toy_root, tmp_path, capsys):
    work = tmp_path / "tok"
    tiny = [
        "--set",
        "model.width=16",
        "--set",
        "model.code_dim=8",
        "--set",
        "model.num_codes=32",
        "--set",
        "model.depth=1",
        "--set",
        "data.batch_size=4",
        "--set",
        "run.log_every=2",
        "--set",
        "run.checkpoint_every=4",
    ]
    assert (
        main(
            [
                "tokenizer",
                "train",
                "--data",
                str(toy_root),
                "--workdir",
                str(work),
                "--steps",
                "4",
                *tiny,
            ]
        )
        == 0
    )
    assert "trained to step 4" in capsys.readouterr().out
    assert (
        main(
            [
                "tokenizer",
                "train",
                "--data",
                str(toy_root),
                "--workdir",
                str(work),
                "--steps",
                "6",
                *tiny,
            ]
        )
        == 2
    )
    assert "--resume" in capsys.readouterr().err
    assert (
        main(
            [
                "tokenizer",
                "train",
                "--data",
                str(toy_root),
                "--workdir",
                str(work),
                "--steps",
                "6",
                "--resume",
                *tiny,
            ]
        )
        == 0
    )
    out_json = tmp_path / "eval.json"
    assert (
        main(
            [
                "tokenizer",
                "eval",
                "--workdir",
                str(work),
                "--data",
                str(toy_root),
                "--split",
                "test",
                "--out",
                str(out_json),
            ]
        )
        == 0
    )
    result = json.loads(out_json.read_text())
    assert set(result) >= {"mpjpe_mm", "mpjpe_mm_by_group", "utilization", "perplexity", "clips",
                           "mpjpe_true_root_mm", "root_fde_mm"}
    assert result["mpjpe_mm"] > 0 and 0 < result["utilization"] <= 1
    # run.json says which statistics the run normalised with: the checkpoint's
    record = json.loads((work / "run.json").read_text())["normalization"]
    tokenizer = driver.load_tokenizer(work)
    assert record["fingerprint"] == tokenizer.normalizer.fingerprint()
    assert record["mode"] == "evaluator" and record["source"].startswith("derived")
    argv = ["tokenizer", "eval", "--workdir", str(work), "--data", str(toy_root), "--split",
            "test", "--crops", "eval", "--out", str(tmp_path / "crops.json")]
    assert main(argv) == 0
    crops = json.loads((tmp_path / "crops.json").read_text())
    assert crops["crops"] == "eval" and crops["frames"] < result["frames"]
    feats = layout.load_features(toy_root, "000000")
    np.save(tmp_path / "f.npy", feats)
    assert (
        main(
            [
                "tokenizer",
                "encode",
                "--workdir",
                str(work),
                str(tmp_path / "f.npy"),
                str(tmp_path / "c.npy"),
            ]
        )
        == 0
    )
    codes = np.load(tmp_path / "c.npy")
    assert codes.shape == (feats.shape[0] // 4,) and codes.dtype == np.int32
    assert (
        main(
            [
                "tokenizer",
                "decode",
                "--workdir",
                str(work),
                str(tmp_path / "c.npy"),
                str(tmp_path / "r.npy"),
            ]
        )
        == 0
    )
    assert np.load(tmp_path / "r.npy").shape == (4 * codes.shape[0], 263)
    np.save(tmp_path / "bad.npy", np.array([0, 99], np.int32))
    assert (
        main(
            [
                "tokenizer",
                "decode",
                "--workdir",
                str(work),
                str(tmp_path / "bad.npy"),
                str(tmp_path / "x.npy"),
            ]
        )
        == 2
    )
    assert "[0, 32)" in capsys.readouterr().err
    assert (
        main(
            [
                "tokenize",
                "--workdir",
                str(work),
                "--data",
                str(toy_root),
                "--out",
                str(tmp_path / "tokens"),
            ]
        )
        == 0
    )
    # T2M-GPT's defaults: the train split only (toy clips all have 40 <= frames < 200), each
    # clip cropped once to a multiple of 4 frames at a seeded offset (tokens.json records it)
    written = sorted(p.stem for p in (tmp_path / "tokens").glob("*.npy"))
    assert written == layout.read_split(toy_root, "train")
    index = json.loads((tmp_path / "tokens" / "tokens.json").read_text())
    assert index["split"] == "train" and [c["id"] for c in index["clips"]] == written
    clip = index["clips"][0]
    cropped = layout.load_features(toy_root, clip["id"])
    cropped = cropped[clip["offset"] : clip["offset"] + clip["frames"]]
    np.save(tmp_path / "crop.npy", cropped)
    assert (
        main(
            [
                "tokenizer",
                "encode",
                "--workdir",
                str(work),
                str(tmp_path / "crop.npy"),
                str(tmp_path / "crop_codes.npy"),
            ]
        )
        == 0
    )
    np.testing.assert_array_equal(
        np.load(tmp_path / "tokens" / f"{clip['id']}.npy"), np.load(tmp_path / "crop_codes.npy")
    )


def test_reconstruction_fid_is_zero_for_perfect_reconstruction(tmp_path):
    from bmocap_jax.configs.evaluator import EvaluatorModelConfig, EvaluatorTrainConfig
    from bmocap_jax.stages.evaluator import train_evaluator

    data = tmp_path / "toy"
    toy.write_toy_dataset(data, clips=40, seed=2, holdout=(), progress=False)
    cfg = EvaluatorTrainConfig(
        model=EvaluatorModelConfig(
            dim_word=8,
            dim_movement_enc_hidden=16,
            dim_movement_latent=16,
            dim_text_hidden=16,
            dim_motion_hidden=16,
            dim_coemb_hidden=16,
        ),
        text="vocab",
        split="all",
        val_split="all",
        movement_steps=2,
        movement_batch_size=8,
        steps=2,
        log_every=1,
        eval_every=2,
        save_every=2,
        eval_batches=1,
    )
    train_evaluator(data, tmp_path / "ev", cfg, seed=0, progress=False)
    perfect = driver.reconstruction_fid(ShiftedRoot(0.0), tmp_path / "ev", data, "all", repeats=2)
    # not exactly 0: the last (length mod 4) frames of a clip repeat its last reconstructed frame
    assert 0.0 <= perfect["fid"] < 0.01
    assert abs(perfect["r_precision_top1"] - perfect["r_precision_top1_real"]) <= 2 / 32
    off = driver.reconstruction_fid(ShiftedRoot(0.3), tmp_path / "ev", data, "all", repeats=2)
    assert off["fid"] > 20 * max(perfect["fid"], 1e-4)
