"""The embedded procedural dataset: deterministic, physically sensible, well-formed."""

import hashlib

import numpy as np
import pytest

from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import toy
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.skeleton import kinematics as kin
from bmocap_jax.skeleton import topology as topo


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("toy")
    summary = toy.write_toy_dataset(out, clips=28, seed=4, progress=False)
    return out, summary


def digest(root):
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(path.relative_to(root).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def test_at_least_twelve_families_with_captions():
    assert len(toy.family_names()) >= 12
    for i, fam in enumerate(toy.family_names()):
        clip = toy.make_clip(0, i)
        assert clip.family == fam
        assert len(clip.captions) == 3 and all(c.tokens for c in clip.captions)
        assert 70 <= clip.joints.shape[0] <= 191


def test_same_seed_same_bytes(dataset, tmp_path):
    root, _ = dataset
    again = tmp_path / "again"
    toy.write_toy_dataset(again, clips=28, seed=4, progress=False)
    assert digest(root) == digest(again)
    other = toy.make_clip(5, 3).joints
    assert not np.allclose(other[:70], toy.make_clip(4, 3).joints[:70])


def test_layout_splits_groups_and_holdout(dataset):
    root, summary = dataset
    groups = layout.read_groups(root)
    ood = set(layout.read_split(root, "ood"))
    assert ood and all(groups[i] in toy.DEFAULT_HOLDOUT for i in ood)
    for split in ("train", "val", "test"):
        ids = layout.read_split(root, split)
        assert not set(ids) & ood
    train, test = set(layout.read_split(root, "train")), set(layout.read_split(root, "test"))
    assert not train & test
    result = layout.load_split(root, "all", joints=True, captions=True)
    assert len(result.clips) == 28 and not result.problems
    mean, std = layout.load_mean_std(root)
    assert np.isfinite(mean).all() and (std > 0).all()


def test_physically_sensible(dataset):
    root, _ = dataset
    result = layout.load_split(root, "all", joints=True)
    groups = layout.read_groups(root)
    # all clips' frames at once: one compiled shape, not one per clip length
    lengths = np.asarray(kin.bone_lengths(np.concatenate([c.joints for c in result.clips])))[:, 1:]
    np.testing.assert_allclose(
        lengths, np.broadcast_to(topo.TARGET_BONE_LENGTHS[1:], lengths.shape), atol=1e-5
    )
    for clip in result.clips:
        j, f = clip.joints, clip.features
        assert abs(j[..., 1].min()) < 1e-5  # on the floor
        contact = f[:, codec.LAYOUT.foot_contact] > 0.5
        feet = j[:, list(topo.FOOT_JOINTS), 1]
        if groups[clip.id] in ("jump", "jumping_jacks"):
            # airborne frames exist; (the velocity-only contact rule also fires at the apex)
            assert feet.min(axis=1).max() > 0.05, clip.id
        else:
            # a foot flagged in contact touches the floor with its heel or toe; the velocity-only
            # rule also fires at slow turning points (a kick's apex), hence a quantile
            lowest = np.minimum(feet[:-1, [0, 2]], feet[:-1, [1, 3]])  # per foot: min(ankle, toe)
            in_contact = contact[:-1, [0, 2]] | contact[:-1, [1, 3]]
            assert np.quantile(lowest[in_contact], 0.9) < 0.08, (
                clip.id
            )  # slow in-place steps count too
        if groups[clip.id] in ("walk", "run", "side_step"):
            assert 0.2 < contact.mean() < 0.95  # alternating stance and swing
        if groups[clip.id] in ("wave", "squat", "bend"):
            assert contact.mean() > 0.95  # feet planted


def test_planted_feet_do_not_slide():
    clip = toy.make_clip(0, 0, "walk")
    ankles = clip.joints[:, [7, 8]]
    speed = np.linalg.norm(np.diff(ankles, axis=0), axis=-1) * toy.FPS
    planted = speed < 0.05
    assert planted.mean() > 0.4  # each foot stands still for most of its stance
    root_speed = (
        np.linalg.norm(np.diff(clip.joints[:, 0, [0, 2]], axis=0), axis=-1).mean() * toy.FPS
    )
    assert 0.6 < root_speed < 1.8


def test_legs_come_from_two_bone_ik_knees_forward():
    clip = toy.make_clip(0, 0, "walk")
    j = clip.joints
    up = np.array([0.0, 1.0, 0.0])
    forward = np.cross(j[:, 1] - j[:, 2], up)  # left hip minus right hip, crossed with up
    forward /= np.linalg.norm(forward, axis=-1, keepdims=True)
    for hip, knee, ankle in ((1, 4, 7), (2, 5, 8)):
        np.testing.assert_allclose(
            np.linalg.norm(j[:, knee] - j[:, hip], axis=-1),
            topo.TARGET_BONE_LENGTHS[knee],
            atol=1e-5,
        )
        np.testing.assert_allclose(
            np.linalg.norm(j[:, ankle] - j[:, knee], axis=-1),
            topo.TARGET_BONE_LENGTHS[ankle],
            atol=1e-5,
        )
        axis = j[:, ankle] - j[:, hip]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        thigh = j[:, knee] - j[:, hip]
        bend = thigh - np.sum(thigh * axis, -1, keepdims=True) * axis  # knee off the hip-ankle line
        assert (np.sum(bend * forward, axis=-1) > 0).all()  # knees bend forward, never backward
