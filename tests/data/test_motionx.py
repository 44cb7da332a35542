"""Motion-X++ in HumanML3D format: grouped loading, paper groups, resampling, translation fix."""

from __future__ import annotations

import numpy as np
import pytest

from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import motionx as mx
from bmocap_jax.errors import DataError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.skeleton import kinematics as kin
from bmocap_jax.skeleton import topology as topo


@pytest.fixture(scope="module")
def sample(humanml3d_samples):
    feats = layout.load_features(humanml3d_samples, "000000")
    joints = layout.load_joints(humanml3d_samples, "000000")
    return feats, joints


def build_nested(root, sample, flat: bool = False):
    """Subsets with a few clips each; texts and joints for some; one broken file."""
    feats, joints = sample
    spec = {
        "idea400": ["a", "b", "c"],
        "HAA500": ["x", "y"],
        "music": ["dance/m1"],
        "kungfu": ["k1"],
        "perform": ["p1", "bad"],
    }
    for subset, names in spec.items():
        for i, name in enumerate(names):
            base = (
                root / layout.FEATURES_DIR / subset if flat else root / subset / layout.FEATURES_DIR
            )
            path = base / f"{name}.npy"
            path.parent.mkdir(parents=True, exist_ok=True)
            n = 40 + 10 * i
            np.save(path, np.zeros((n, 100), np.float32) if name == "bad" else feats[:n])
            if subset == "idea400":
                jbase = (
                    root / layout.JOINTS_DIR / subset if flat else root / subset / layout.JOINTS_DIR
                )
                jbase.mkdir(parents=True, exist_ok=True)
                np.save(jbase / f"{name}.npy", joints[:n])
                tbase = (
                    root / layout.TEXTS_DIR / subset if flat else root / subset / layout.TEXTS_DIR
                )
                tbase.mkdir(parents=True, exist_ok=True)
                (tbase / f"{name}.txt").write_text(f"a person does {name}\n")
    return spec


@pytest.mark.parametrize("flat", [False, True])
def test_load_groups_and_ids(tmp_path, sample, flat):
    build_nested(tmp_path, sample, flat)
    res = mx.load_motionx(tmp_path)
    ids = sorted(c.id for c in res.clips)
    assert ids == sorted(
        [
            "idea400/a",
            "idea400/b",
            "idea400/c",
            "HAA500/x",
            "HAA500/y",
            "music/dance/m1",
            "kungfu/k1",
            "perform/p1",
        ]
    )
    assert [p.id for p in res.problems] == ["perform/bad"] and "shape" in res.problems[0].reason
    by_id = {c.id: c for c in res.clips}
    assert by_id["music/dance/m1"].group == "music" and by_id["HAA500/y"].group == "HAA500"
    np.testing.assert_array_equal(by_id["idea400/b"].features, sample[0][:50])
    counts = mx.group_counts(res)
    assert counts["groups"] == {"Daily": 3, "Sports": 2, "Dance": 1, "Overall": 8}
    assert counts["subsets"]["kungfu"] == 1
    grouped = mx.clips_by_paper_group(res)
    assert [c.id for c in grouped["Sports"]] == ["HAA500/x", "HAA500/y"] and len(
        grouped["Overall"]
    ) == 8


def test_paper_groups_and_subset_filter(tmp_path, sample):
    build_nested(tmp_path, sample)
    assert mx.PAPER_GROUPS == {"Daily": ("idea400",), "Sports": ("haa500",), "Dance": ("music",)}
    assert sum(mx.PAPER_SUBSET_COUNTS.values()) == 25865  # the paper's Overall
    assert mx.paper_group("HAA500") == "Sports" and mx.paper_group("kungfu") is None
    res = mx.load_motionx(tmp_path, subsets=["haa500", "IDEA400"], joints=True, captions=True)
    assert {c.group for c in res.clips} == {"idea400"}
    # idea400 has joints and texts; haa500 has neither, so its clips are reported, not loaded.
    idea = [c for c in res.clips if c.group == "idea400"]
    assert (
        len(idea) == 3
        and idea[0].captions[0].text == "a person does a"
        and idea[0].joints.shape == (40, 22, 3)
    )
    assert {p.id for p in res.problems} == {"HAA500/x", "HAA500/y"}
    with pytest.raises(DataError, match="not found; available"):
        mx.load_motionx(tmp_path, subsets=["fitness"])
    with pytest.raises(DataError, match="no Motion-X subsets"):
        mx.load_motionx(tmp_path / "idea400" / "texts")


def test_frame_limits(tmp_path, sample):
    build_nested(tmp_path, sample)
    res = mx.load_motionx(tmp_path, subsets=["idea400"], min_frames=45, max_frames=55)
    assert [c.id for c in res.clips] == ["idea400/b"]
    assert sorted(p.reason.split(":")[0] for p in res.problems) == ["too long", "too short"]


def test_resample_joints_keeps_bones_and_follows_great_circles():
    n, rate = 31, np.deg2rad(9.0)  # 9 degrees per 30-fps frame
    t = np.arange(n)
    pose = np.asarray(topo.TARGET_OFFSETS, np.float64)
    joints = np.zeros((n, 22, 3))
    for k in range(1, 22):  # rest pose, then swing the left elbow->wrist bone about the X axis
        joints[:, k] = joints[:, topo.PARENTS[k]] + pose[k]
    w, e = topo.JOINT_INDEX["left_wrist"], topo.JOINT_INDEX["left_elbow"]
    length = topo.TARGET_BONE_LENGTHS[w]
    joints[:, w] = joints[:, e] + length * np.stack([0 * t, -np.cos(rate * t), np.sin(rate * t)], 1)
    joints[:, :, 2] += 0.05 * t[:, None]  # the whole body drifts along +Z
    out = mx.resample_joints(joints, 30.0, 20.0)
    assert out.shape == (21, 22, 3)  # 1 s -> 21 frames at 20 fps
    np.testing.assert_allclose(out[::2], joints[::3], atol=1e-5)  # shared instants are exact
    tt = np.arange(21) * 1.5
    want = np.stack([0 * tt, -np.cos(rate * tt), np.sin(rate * tt)], 1) * length
    np.testing.assert_allclose(out[:, w] - out[:, e], want, atol=1e-5)  # halfway frames on the arc
    lengths = np.asarray(kin.bone_lengths(out))
    np.testing.assert_allclose(
        lengths[:, 1:], np.broadcast_to(topo.TARGET_BONE_LENGTHS[1:], (21, 21)), atol=1e-5
    )
    np.testing.assert_allclose(out[:, 0, 2], 0.05 * tt, atol=1e-6)


def test_undo_translation_doubling_halves_root_travel(sample):
    joints = sample[1]
    fixed = mx.undo_translation_doubling(joints)
    travel = joints[:, 0] - joints[0, 0]
    np.testing.assert_allclose(fixed[:, 0] - fixed[0, 0], 0.5 * travel, atol=1e-6)
    np.testing.assert_allclose(
        fixed - fixed[:, :1], joints - joints[:, :1], atol=1e-6
    )  # pose intact


def test_resampled_load_reencodes(tmp_path, sample):
    build_nested(tmp_path, sample)
    res = mx.load_motionx(tmp_path, subsets=["idea400", "kungfu"], fps=20.0, joints=True)
    by_id = {c.id: c for c in res.clips}
    # idea400/a has 40 joint frames at 30 fps -> 27 at 20 fps -> 26 feature rows.
    a = by_id["idea400/a"]
    assert a.features.shape == (26, codec.FEATURE_DIM) and a.joints.shape == (26, 22, 3)
    np.testing.assert_allclose(np.asarray(codec.decode(a.features)), a.joints, atol=1e-6)
    assert by_id["kungfu/k1"].features.shape[0] == 26  # from features only: decoded first
    fixed = mx.load_motionx(tmp_path, subsets=["idea400"], undo_double_translation=True)
    raw = mx.load_motionx(tmp_path, subsets=["idea400"])
    step = lambda f: np.abs(f[:, codec.LAYOUT.root_linear_velocity]).sum()  # noqa: E731
    ratio = step(fixed.clips[0].features) / step(raw.clips[0].features[:-1])
    assert 0.4 < ratio < 0.6


def test_decode_features_pads_without_changing_the_result(sample):
    feats, _ = sample
    for n in (5, 116):
        np.testing.assert_allclose(
            mx.decode_features(feats[:n]), np.asarray(codec.decode(feats[:n])), atol=1e-6
        )
