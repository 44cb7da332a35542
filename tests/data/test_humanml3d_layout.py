"""Dataset layout: reading the real samples, writing atomically, reporting missing/broken clips."""

import numpy as np
import pytest

from bmocap_jax import fileio
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.errors import DataError


def test_real_samples_load_and_report_missing(humanml3d_samples):
    result = layout.load_split(humanml3d_samples, "all", joints=True)
    assert sorted(c.id for c in result.clips) == ["000000", "012314"]
    assert len(result.problems) == 29228 - 2
    assert all(p.reason.startswith("missing") for p in result.problems)
    assert "29226 missing" in result.summary()
    clip = next(c for c in result.clips if c.id == "000000")
    assert clip.features.dtype == np.float32 and clip.features.shape == (
        116,
        263,
    )  # float64 on disk
    assert clip.joints.shape == (116, 22, 3)


def test_real_captions_and_splits(humanml3d_samples):
    caps = layout.read_captions(humanml3d_samples / "texts" / "000000.txt")
    assert len(caps) == 4
    assert caps[0].text.startswith("a man kicks something")
    assert caps[0].tokens[:3] == ("a/DET", "man/NOUN", "kick/VERB")
    assert (caps[0].start, caps[0].end) == (0.0, 0.0)
    assert "000000" in layout.read_split(humanml3d_samples, "test")
    assert "012314" in layout.read_split(humanml3d_samples, "train")
    mean, std = layout.load_mean_std(humanml3d_samples)
    assert mean.shape == std.shape == (263,) and (std > 0).all()


def test_caption_line_parsing_edge_cases():
    c = layout.parse_caption_line("a person waves#a/DET person/NOUN wave/VERB#nan#1.5")
    assert (c.start, c.end) == (0.0, 1.5)
    assert layout.parse_caption_line(c.to_line()) == c
    with pytest.raises(DataError, match="empty caption"):
        layout.parse_caption_line("#a/DET#0#0", "f.txt")


def test_write_then_read_round_trip(tmp_path):
    feats = np.random.default_rng(0).normal(size=(50, 263)).astype(np.float32)
    joints = np.random.default_rng(1).normal(size=(50, 22, 3)).astype(np.float32)
    caps = [layout.Caption("a person walks", ("a/DET", "person/NOUN", "walk/VERB"))]
    layout.write_clip(tmp_path, "c1", joints=joints, features=feats, captions=caps)
    layout.write_split(tmp_path, "train", ["c1", "c2"])
    layout.write_groups(tmp_path, {"c1": "walk"})
    result = layout.load_split(tmp_path, "train", joints=True, captions=True)
    assert [c.id for c in result.clips] == ["c1"] and result.clips[0].group == "walk"
    np.testing.assert_array_equal(result.clips[0].features, feats)
    assert result.clips[0].captions == tuple(caps)
    assert [p.id for p in result.problems] == ["c2"]
    assert not list(tmp_path.rglob("*.tmp"))  # nothing half-written left behind


def test_broken_clips_are_reported_not_raised(tmp_path):
    good = np.zeros((30, 263), np.float32)
    layout.write_clip(tmp_path, "good", features=good)
    bad_shape = np.zeros((30, 262), np.float32)
    fileio.save_npy(tmp_path / "new_joint_vecs" / "shape.npy", bad_shape)
    nan = good.copy()
    nan[3, 7] = np.nan
    fileio.save_npy(tmp_path / "new_joint_vecs" / "nan.npy", nan)
    (tmp_path / "new_joint_vecs" / "garbage.npy").write_bytes(b"not an npy file")
    fileio.save_npy(tmp_path / "new_joint_vecs" / "short.npy", good[:5])
    result = layout.load_clips(
        tmp_path, ["good", "shape", "nan", "garbage", "short", "absent"], min_frames=10
    )
    reasons = {p.id: p.reason for p in result.problems}
    assert [c.id for c in result.clips] == ["good"]
    assert "expected (T, 263)" in reasons["shape"]
    assert "non-finite" in reasons["nan"] and "[3]" in reasons["nan"]
    assert "unreadable" in reasons["garbage"]
    assert "too short" in reasons["short"]
    assert reasons["absent"].startswith("missing")


def test_missing_split_file_names_the_alternatives(tmp_path):
    layout.write_split(tmp_path, "train", ["a"])
    with pytest.raises(DataError, match="split file .*nope.txt not found .*train"):
        layout.read_split(tmp_path, "nope")


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
    target = tmp_path / "x.txt"
    fileio.write_text(target, "old")
    with pytest.raises(RuntimeError):
        with fileio.atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert target.read_text() == "old"
    assert not list(tmp_path.glob(".x.txt.*"))


@pytest.mark.parametrize(
    "array",
    [
        np.random.default_rng(0).normal(size=(5, 263)).astype(np.float32),
        np.asfortranarray(np.random.default_rng(1).normal(size=(4, 22, 3))),
        np.arange(6, dtype=">i4").reshape(2, 3),
        np.zeros((0, 263), np.float32),
        np.float64(2.5) * np.ones(()),
    ],
    ids=["float32", "fortran", "big_endian", "empty", "scalar"],
)
def test_npy_reader_equals_np_load(tmp_path, array):
    """The one-open reader gives what np.load gives: values, dtype, shape, memory order, and a
    writable array."""
    path = tmp_path / "a.npy"
    np.save(path, array)
    got, want = layout.load_npy(path), np.load(path)
    assert got.dtype == want.dtype and got.shape == want.shape
    assert got.flags.f_contiguous == want.flags.f_contiguous and got.flags.writeable
    np.testing.assert_array_equal(got, want)
