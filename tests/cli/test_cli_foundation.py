"""The `bmocap` command: features encode/decode, make-toy-data, data check, and bad input."""

import numpy as np

from bmocap_jax.cli.main import main


def test_features_encode_decode_round_trip(humanml3d_samples, tmp_path):
    joints = np.load(humanml3d_samples / "new_joints" / "012314.npy")
    feats = np.load(humanml3d_samples / "new_joint_vecs" / "012314.npy")
    src = tmp_path / "j.npy"
    np.save(src, joints)
    assert main(["features", "encode", str(src), str(tmp_path / "f.npy")]) == 0
    ours = np.load(tmp_path / "f.npy")
    assert ours.shape == (169, 263)
    np.testing.assert_allclose(ours[:100], feats[:100], atol=5e-5)
    np.save(tmp_path / "vecs.npy", feats)
    assert main(["features", "decode", str(tmp_path / "vecs.npy"), str(tmp_path / "j2.npy")]) == 0
    np.testing.assert_allclose(np.load(tmp_path / "j2.npy"), joints, atol=1e-5)
    assert (
        main(
            [
                "features",
                "decode",
                str(tmp_path / "vecs.npy"),
                str(tmp_path / "j3.npy"),
                "--from",
                "rotations",
            ]
        )
        == 0
    )
    np.testing.assert_allclose(np.load(tmp_path / "j3.npy"), joints, atol=1e-5)


def test_features_batch_and_corrected_mode(humanml3d_samples, tmp_path):
    joints = np.load(humanml3d_samples / "new_joints" / "000000.npy")[:80]
    np.save(tmp_path / "batch.npy", np.stack([joints, joints[::-1]]))
    assert (
        main(
            [
                "features",
                "encode",
                str(tmp_path / "batch.npy"),
                str(tmp_path / "f.npy"),
                "--mode",
                "corrected",
            ]
        )
        == 0
    )
    assert np.load(tmp_path / "f.npy").shape == (2, 79, 263)


def test_bad_input_fails_clearly_and_writes_nothing(tmp_path, capsys):
    bad = np.zeros((10, 21, 3), np.float32)
    np.save(tmp_path / "bad.npy", bad)
    out = tmp_path / "out.npy"
    assert main(["features", "encode", str(tmp_path / "bad.npy"), str(out)]) == 2
    err = capsys.readouterr().err
    assert "bad.npy" in err and "(T, 22, 3)" in err
    assert not out.exists()
    nan = np.zeros((10, 22, 3), np.float32)
    nan[4] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    assert main(["features", "encode", str(tmp_path / "nan.npy"), str(out)]) == 2
    assert "non-finite" in capsys.readouterr().err and not out.exists()
    assert main(["features", "decode", str(tmp_path / "missing.npy"), str(out)]) == 2
    assert "file not found" in capsys.readouterr().err
    short = np.zeros((1, 22, 3), np.float32)
    np.save(tmp_path / "short.npy", short)
    assert main(["features", "encode", str(tmp_path / "short.npy"), str(out)]) == 2
    assert "fewer than the 2 needed" in capsys.readouterr().err


def test_make_toy_data_and_check(tmp_path, capsys):
    out = tmp_path / "toy"
    assert (
        main(["make-toy-data", str(out), "--clips", "14", "--seed", "1", "--holdout", "wave"]) == 0
    )
    assert (out / "ood.txt").read_text().split() == ["000004"]
    assert main(["data", "check", str(out), "--joints", "--texts"]) == 0
    assert "14 clips loaded" in capsys.readouterr().out
    assert main(["make-toy-data", str(tmp_path / "x"), "--holdout", "dance"]) == 2
    assert "unknown held-out families" in capsys.readouterr().err


def test_progress_bars_redraw_rarely_off_a_terminal(tmp_path, monkeypatch, capsys):
    """Into a log file (not a terminal) a bar redraws at most once a minute: few lines, not one
    per update."""
    import io
    import os

    from tqdm import tqdm

    from bmocap_jax.cli.main import main

    monkeypatch.delenv("TQDM_MININTERVAL", raising=False)
    assert main(["data", "check", str(tmp_path / "nowhere")]) == 2  # stderr is captured
    assert os.environ["TQDM_MININTERVAL"] == "60"
    log = io.StringIO()
    for _ in tqdm(range(2000), file=log, disable=False):
        pass
    assert log.getvalue().count("\r") <= 3
    monkeypatch.delenv("TQDM_MININTERVAL")
    log = io.StringIO()
    for _ in tqdm(range(2000), file=log, disable=False, miniters=1, mininterval=0):
        pass
    assert log.getvalue().count("\r") > 1000  # the default redraws: what the setting prevents
