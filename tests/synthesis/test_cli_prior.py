"""`bmocap prior check` on the shared data."""

from __future__ import annotations

import numpy as np

from bmocap_jax.cli.main import main
from bmocap_jax.stages import pose_prior as prior_data
from bmocap_jax.synthesis import prior as pr


def test_check_akhter17_and_humanml22(tmp_path, pose_prior_dir, clip_joints, capsys, monkeypatch):
    s1 = prior_data.load_test_pose(pose_prior_dir).T  # (3, 17)
    np.save(tmp_path / "s1.npy", np.stack([s1, s1 * np.array([[1.0], [1.0], [-1.0]])]))
    out = tmp_path / "flags.npy"
    assert main(["prior", "check", str(tmp_path / "s1.npy"), "--skeleton", "akhter17",
                 "--prior-dir", str(pose_prior_dir), "--out", str(out)]) == 0
    flags = np.load(out)
    assert flags.shape == (2, 16) and flags.dtype == bool and flags[0].all() and not flags[1].all()
    monkeypatch.setenv(prior_data.ENV_VAR, str(pose_prior_dir))
    loaded = prior_data.load_pose_prior(pose_prior_dir)
    for clip, mode in (("000000", None), ("000000", "uncalibrated"), ("012314", "no-feet")):
        np.save(tmp_path / "clip.npy", clip_joints[clip])
        capsys.readouterr()
        args = ["prior", "check", str(tmp_path / "clip.npy"), "--skeleton", "humanml22",
                "--out", str(out)] + (["--check-mode", mode] if mode else [])
        assert main(args) == 0
        flags = np.load(out)
        expected = pr.check_humanml22(pr.with_check_mode(loaded, mode or "calibrated"),
                                      clip_joints[clip])
        np.testing.assert_array_equal(flags, np.asarray(expected))
        text = capsys.readouterr().out
        assert f"check mode: {mode or 'calibrated'}" in text
        assert ("knee offsets R/L 12.8/-16.4 deg" in text) == (mode is None)
        share = (flags.sum(1) == 13).mean()
        assert share >= 0.8 or mode == "uncalibrated"  # the default passes real poses
        assert f"13: {int((flags.sum(1) == 13).sum())}\n" in text
        assert f"13/13 in {100 * share:.1f}% of poses" in text


def test_check_rejects_bad_input(tmp_path, pose_prior_dir, capsys, monkeypatch):
    np.save(tmp_path / "bad.npy", np.zeros((4, 22, 2)))
    rc = main(["prior", "check", str(tmp_path / "bad.npy"), "--skeleton", "humanml22",
               "--prior-dir", str(pose_prior_dir), "--out", str(tmp_path / "f.npy")])
    assert rc == 2 and "expected (N, 22, 3)" in capsys.readouterr().err
    monkeypatch.delenv(prior_data.ENV_VAR, raising=False)
    np.save(tmp_path / "ok.npy", np.zeros((3, 17)))
    rc = main(
        [
            "prior",
            "check",
            str(tmp_path / "ok.npy"),
            "--skeleton",
            "akhter17",
            "--out",
            str(tmp_path / "f.npy"),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "BMOCAP_POSE_PRIOR_DIR" in err and "--prior fallback" in err
    assert not (tmp_path / "f.npy").exists()
