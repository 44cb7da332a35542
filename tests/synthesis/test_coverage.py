"""Coverage statistics against hand-computed values, the figure, and `bmocap coverage`."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from bmocap_jax.cli.main import main
from bmocap_jax.skeleton import bones
from bmocap_jax.synthesis import coverage as cov


def _hist(cells: dict[tuple[int, int], float]) -> np.ndarray:
    h = np.zeros((121, 61))
    for (i, j), v in cells.items():
        h[i, j] = v
    return h


def test_statistics_on_handmade_histograms():
    p = _hist({(0, 0): 1, (0, 1): 1})  # synthetic: cells a, b
    q = _hist({(0, 1): 3, (5, 5): 3})  # real: cells b, c (counts scale away)
    # P = (1/2, 1/2, 0), Q = (0, 1/2, 1/2), M = (1/4, 1/2, 1/4): JS = ln 2 / 2, TV = 1/2.
    assert cov.js_divergence(p, q) == pytest.approx(0.5 * math.log(2))
    assert cov.total_variation(p, q) == pytest.approx(0.5)
    assert cov.expansion(p, q) == pytest.approx(0.5)  # 1 new cell / 2 original cells
    assert (
        cov.js_divergence(p, p) == 0.0
        and cov.total_variation(p, p) == 0.0
        and cov.expansion(p, p) == 0.0
    )
    disjoint = _hist({(100, 50): 2})
    assert cov.js_divergence(disjoint, q) == pytest.approx(math.log(2))
    assert cov.total_variation(disjoint, q) == pytest.approx(1.0)
    assert cov.expansion(p, np.zeros((121, 61))) == 2.0  # max(|orig|, 1) = 1
    # An unequal case by hand: P = (3/4, 1/4), Q = (1/4, 3/4).
    a, b = _hist({(1, 1): 3, (2, 2): 1}), _hist({(1, 1): 1, (2, 2): 3})
    kl = 0.75 * math.log(0.75 / 0.5) + 0.25 * math.log(0.25 / 0.5)
    assert cov.js_divergence(a, b) == pytest.approx(kl)
    assert cov.total_variation(a, b) == pytest.approx(0.5)


def test_table_mean_row_and_formats():
    rng = np.random.default_rng(0)
    real = rng.integers(0, 3, (21, 121, 61))
    syn = rng.integers(0, 3, (21, 121, 61))
    table = cov.coverage_table(real, syn)
    assert table.js.shape == (21,) and table.bones[20] == "right_elbow->right_wrist"
    assert table.mean["tv"] == pytest.approx(table.tv.mean())
    assert table.js[3] == pytest.approx(cov.js_divergence(syn[3], real[3]))
    csv = cov.format_csv(table).splitlines()
    assert len(csv) == 23 and csv[-1].startswith("mean,mean,")
    md = cov.format_markdown(table)
    assert "| 21 | right_elbow->right_wrist |" in md and "**Mean**" in md


def test_histograms_match_hand_binning(real_poses, prior):
    poses, _ = real_poses
    hist = cov.bone_histograms(poses, prior.frame_spec)  # one padded chunk
    assert hist.shape == (21, 121, 61) and (hist.sum(axis=(1, 2)) == len(poses)).all()
    flat = np.asarray(
        jax.jit(lambda j: bones.direction_bins(bones.coverage_directions(j, prior.frame_spec)))(
            poses
        )
    )
    for k in (0, 14, 20):
        expect = np.bincount(flat[:, k], minlength=121 * 61).reshape(121, 61)
        np.testing.assert_array_equal(hist[k], expect)


def test_hdr_threshold_and_figure(real_poses, prior):
    prob = np.array([0.5, 0.3, 0.15, 0.05])
    assert cov.hdr_threshold(prob, 0.5) == 0.5 and cov.hdr_threshold(prob, 0.9) == 0.15
    poses, _ = real_poses
    hist = cov.bone_histograms(poses, prior.frame_spec)
    fig = cov.density_figure(hist, hist, "left_elbow->left_wrist")
    assert len(fig.axes) >= 2 and "left_elbow->left_wrist" in fig._suptitle.get_text()
    assert cov.bone_index("right_wrist") == 20
    with pytest.raises(KeyError):
        cov.bone_index("tail")


def test_coverage_command(tmp_path, humanml3d_samples, pose_prior_dir, clip_joints, capsys):
    syn = tmp_path / "syn.npy"
    np.save(syn, clip_joints["012314"][::2][None])  # (1, T, 22, 3)
    out = tmp_path / "report"
    rc = main(
        [
            "coverage",
            str(humanml3d_samples),
            str(syn),
            "--out",
            str(out),
            "--prior-dir",
            str(pose_prior_dir),
            "--bones",
            "right_wrist",
        ]
    )
    assert rc == 0
    csv = (out / "coverage.csv").read_text().splitlines()
    assert len(csv) == 23 and csv[0] == "index,bone,js,tv,expansion"
    # A subset of the real frames: no new cells.
    assert all(float(line.split(",")[4]) == 0.0 for line in csv[1:])
    assert "Real frames: 286" in (out / "coverage.md").read_text()
    assert (out / "right_elbow_to_right_wrist.png").read_bytes()[:4] == b"\x89PNG"
    rc = main(["coverage", str(humanml3d_samples), str(tmp_path / "missing.npy"), "--out", str(out),
               "--prior-dir", str(pose_prior_dir)])
    assert rc == 2 and "missing.npy" in capsys.readouterr().err


def test_rarity_table_and_pose_weight_closed_forms(real_poses, prior):
    counts = np.zeros((21, 121, 61))
    counts[:, 0, :3] = [0, 1, 3]  # occupied mean 2 -> rarity 1, 1 / 1.5, 1 / 2.5
    table = cov.rarity_table(counts)
    np.testing.assert_allclose(table[:, :3], np.broadcast_to([1, 1 / 1.5, 0.4], (21, 3)), 1e-6)
    # A real set of copies of one pose: each bone has one bin, at the mean -> rarity 1/2.
    poses, _ = real_poses
    copies = np.broadcast_to(poses[:1], poses.shape)  # the shape binned above: no new compile
    own = cov.rarity_table(cov.bone_histograms(copies, prior.frame_spec))
    weight = jax.jit(lambda r: cov.pose_weight(poses[0], r, prior.frame_spec, 3.0))
    assert float(weight(own)) == pytest.approx(0.5**3, rel=1e-6)
    assert float(weight(np.ones_like(own))) == 1.0  # no bin seen: rarity 1 for every bone
