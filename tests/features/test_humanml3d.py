"""The 263-dim codec against the released HumanML3D samples, an independent numpy version and
invariants."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax.data import toy
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.skeleton import rotations as rot
from bmocap_jax.skeleton import topology as topo
from tests.reference import humanml3d_numpy as ref

IDS = ("000000", "012314")
# Max abs error per group of re-encoding released new_joints, as measured with the official code
# (reference/humanml3d.md section 5); the residual sits in the last ~60 rows (smoothing edge).
OFFICIAL_RESIDUAL = {
    "012314": {
        "root_rot_velocity": 3.0e-4,
        "root_linear_velocity": 1.4e-4,
        "root_height": 3.6e-7,
        "ric": 6.8e-3,
        "rot6d": 1.3e-2,
        "local_velocity": 4.1e-4,
        "foot_contact": 0.0,
    },
    "000000": {
        "root_rot_velocity": 4.2e-6,
        "root_linear_velocity": 9.2e-8,
        "root_height": 2.4e-7,
        "ric": 5.8e-5,
        "rot6d": 2.0e-4,
        "local_velocity": 2.1e-6,
        "foot_contact": 0.0,
    },
}


@pytest.fixture(scope="module")
def samples(humanml3d_samples):
    out = {}
    for cid in IDS:
        joints = np.load(humanml3d_samples / "new_joints" / f"{cid}.npy")
        feats = np.load(humanml3d_samples / "new_joint_vecs" / f"{cid}.npy").astype(np.float32)
        out[cid] = (joints, feats)
    return out


def test_layout_slices():
    lay = codec.LAYOUT
    assert lay.dim == 263 == codec.FEATURE_DIM
    assert (lay.ric.start, lay.ric.stop, lay.rot6d.stop, lay.local_velocity.stop) == (
        4,
        67,
        193,
        259,
    )
    widths = [s.stop - s.start for s in lay.groups().values()]
    assert widths == [1, 2, 1, 63, 126, 66, 4] and sum(widths) == 263
    assert codec.FeatureLayout(21).dim == 251  # KIT-ML


def test_decode_reproduces_released_joints(samples):
    for joints, feats in samples.values():
        np.testing.assert_allclose(codec.decode(feats), joints, atol=1e-5)
        np.testing.assert_allclose(codec.decode_rotations(feats), joints, atol=1e-5)


def test_encode_released_joints_within_official_residual(samples):
    for cid, (joints, feats) in samples.items():
        ours = np.asarray(codec.encode(joints))
        assert ours.shape == (joints.shape[0] - 1, 263)
        expected = feats[: ours.shape[0]]
        for name, sl in codec.LAYOUT.groups().items():
            err = np.abs(ours[:, sl] - expected[:, sl]).max()
            assert err <= OFFICIAL_RESIDUAL[cid][name] * 1.1 + 3e-6, (cid, name, err)
            far = np.abs(ours[:-60, sl] - expected[:-60, sl]).max()
            assert far < 5e-5, (cid, name, far)  # away from the smoothing edge: float noise only


def test_restoring_dropped_frame_closes_the_gap(samples):
    """With the frame new_joints lacks rebuilt from the last local velocity, every row matches."""
    for joints, feats in samples.values():
        full = codec.restore_dropped_frame(jnp.asarray(joints), jnp.asarray(feats))
        ours = np.asarray(codec.encode(full))
        assert ours.shape == feats.shape
        np.testing.assert_allclose(ours, feats, atol=1e-5)


def _padded(joints, n=200):
    return np.concatenate([joints, np.repeat(joints[-1:], n - len(joints), 0)])


def test_jax_encoder_matches_independent_numpy(samples):
    clips = [j for j, _ in samples.values()] + [toy.make_clip(5, i).joints for i in range(0, 14, 3)]
    for joints in clips:  # one padded shape: one compile
        expected = ref.encode(joints, topo.TARGET_BONE_LENGTHS.astype(np.float64))
        ours = np.asarray(codec.encode(_padded(joints), length=len(joints)))[: len(joints) - 1]
        np.testing.assert_allclose(ours, expected, atol=2e-4)
        decoded = np.asarray(
            codec.decode(np.pad(expected.astype(np.float32), ((0, 199 - len(expected)), (0, 0))))
        )
        np.testing.assert_allclose(decoded[: len(expected)], ref.decode(expected), atol=1e-5)


def test_padded_batch_equals_single_clips(samples):
    clips = [samples["000000"][0], samples["012314"][0]]
    n = max(c.shape[0] for c in clips) + 7
    padded = np.stack(
        [np.concatenate([c, np.zeros((n - c.shape[0], 22, 3), np.float32)]) for c in clips]
    )
    lengths = np.array([c.shape[0] for c in clips], np.int32)
    feats, mask = codec.encode_batch(padded, lengths)
    for i, c in enumerate(clips):
        single = np.asarray(codec.encode(c))
        np.testing.assert_allclose(feats[i, : single.shape[0]], single, atol=1e-5)
        assert not np.asarray(feats[i, single.shape[0]:]).any()
        assert int(mask[i].sum()) == single.shape[0]
    decoded = np.asarray(codec.decode(feats, mask))
    assert not decoded[0, lengths[0] - 1:].any()


@pytest.mark.parametrize("mode", codec.MODES)
def test_invariant_to_global_yaw_and_translation(samples, mode):
    joints = samples["012314"][0]
    q = rot.quat_about_axis(jnp.array([0.0, 1.0, 0.0]), 1.1)
    moved = np.asarray(rot.qrot(q, joints)) + np.array([3.0, 0.4, -2.0], np.float32)
    np.testing.assert_allclose(
        codec.encode(moved, mode=mode), codec.encode(joints, mode=mode), atol=5e-5
    )


@pytest.mark.parametrize("mode", codec.MODES)
def test_encode_decode_encode_is_stable(mode):
    joints = toy.make_clip(1, 0, "walk").joints
    feats = np.asarray(codec.encode(joints, mode=mode))
    recovered = np.asarray(codec.decode(feats))
    # positions recovered from ric and by FK of rot6d agree (the convention is self-consistent)
    np.testing.assert_allclose(codec.decode_rotations(feats, mode=mode), recovered, atol=1e-5)
    again = np.asarray(codec.encode(recovered, mode=mode))
    n = again.shape[0] - 60  # away from the end, where one frame fewer changes the smoothing
    np.testing.assert_allclose(again[:n], feats[:n], atol=2e-4)


def turning_clip(turns: float = 1.5, frames: int = 160) -> np.ndarray:
    """A standing pose spun about +Y by `turns` full turns."""
    pose = toy.make_clip(2, 0, "wave").joints[0]
    angles = np.linspace(0, 2 * np.pi * turns, frames, dtype=np.float32)
    q = rot.quat_about_axis(jnp.array([0.0, 1.0, 0.0]), jnp.asarray(angles))
    return np.asarray(rot.qrot(q[:, None], pose[None]))


def test_reference_mode_quirks_and_corrected_mode():
    joints = turning_clip()
    ref_feats = np.asarray(codec.encode(joints, mode="reference"))
    cor_feats = np.asarray(codec.encode(joints, mode="corrected"))
    step = 2 * np.pi * 1.5 / 159 / 2  # half the per-frame yaw
    # corrected: the true yaw rate away from the smoothing edges, and an exact reconstruction
    np.testing.assert_allclose(np.abs(cor_feats[60:100, 0]), step, rtol=0.01)
    cor_canon = np.asarray(codec.canonicalize(jnp.asarray(joints), "corrected"))[:-1]
    np.testing.assert_allclose(codec.decode(cor_feats), cor_canon, atol=1e-5)
    # reference: the yaw rate flips sign for a frame each time the heading passes 180 degrees,
    # so the decoded trajectory drifts from the motion it came from
    signs = np.sign(ref_feats[1:, 0])
    assert (signs != np.median(signs)).sum() >= 1
    ref_canon = np.asarray(codec.canonicalize(jnp.asarray(joints), "reference"))[:-1]
    assert np.abs(np.asarray(codec.decode(ref_feats)) - ref_canon).max() > 1e-2


def test_first_row_jump_only_in_reference_mode(samples):
    joints = samples["012314"][0]
    ref_feats = np.asarray(codec.encode(joints, mode="reference"))
    cor_feats = np.asarray(codec.encode(joints, mode="corrected"))
    assert abs(ref_feats[0, 0]) > 10 * np.abs(ref_feats[1:5, 0]).max()
    assert abs(cor_feats[0, 0]) < 3 * np.abs(cor_feats[1:5, 0]).max() + 1e-3


def test_foot_contacts_rule(samples):
    joints, feats = samples["000000"]
    step = np.sum((joints[1:, [7, 10, 8, 11]] - joints[:-1, [7, 10, 8, 11]]) ** 2, -1)
    np.testing.assert_array_equal(feats[:-1, 259:263], (step < 0.002).astype(np.float32))


def test_mirror_is_an_involution_and_swaps_feet(samples):
    feats = samples["012314"][1]
    mirrored = np.asarray(codec.mirror_features(feats))
    np.testing.assert_allclose(codec.mirror_features(mirrored), feats, atol=1e-7)
    np.testing.assert_array_equal(mirrored[:, 259:261], feats[:, 261:263])
    joints = samples["012314"][0]
    np.testing.assert_allclose(codec.mirror_joints(codec.mirror_joints(joints)), joints)


def test_smoothing_matches_scipy():
    from scipy.ndimage import gaussian_filter1d

    x = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    np.testing.assert_allclose(
        codec.smooth_nearest(jnp.asarray(x), 20.0),
        gaussian_filter1d(x, 20, axis=0, mode="nearest"),
        atol=1e-6,
    )
    # with a length, frames past it are ignored (nearest boundary at the clip's own end)
    np.testing.assert_allclose(
        codec.smooth_nearest(jnp.asarray(x), 5.0, length=30)[:30],
        gaussian_filter1d(x[:30], 5, axis=0, mode="nearest"),
        atol=1e-6,
    )


def test_smoothing_in_blocks_matches_scipy_across_block_edges():
    """Longer than several band blocks (and not a multiple of one), padded past its length, 1-D
    and 3-D: every output frame sees the whole kernel, clamped at the clip's own ends."""
    from scipy.ndimage import gaussian_filter1d

    n, valid = 3 * codec.SMOOTH_BLOCK + 17, 2 * codec.SMOOTH_BLOCK + 5
    x = np.random.default_rng(1).normal(size=(n, 3)).astype(np.float32)
    smoothed = np.asarray(codec.smooth_nearest(jnp.asarray(x), 20.0, length=valid))
    np.testing.assert_allclose(
        smoothed[:valid], gaussian_filter1d(x[:valid], 20, axis=0, mode="nearest"), atol=1e-6)
    np.testing.assert_allclose(
        codec.smooth_nearest(jnp.asarray(x[:, 0]), 20.0),
        gaussian_filter1d(x[:, 0], 20, mode="nearest"), atol=1e-6)
    short = x[:7]  # shorter than the kernel's radius
    np.testing.assert_allclose(
        codec.smooth_nearest(jnp.asarray(short), 20.0),
        gaussian_filter1d(short, 20, axis=0, mode="nearest"), atol=1e-6)


def test_encode_compiles_once_per_shape():
    import chex

    clip = toy.make_clip(3, 1).joints[:80]

    @chex.assert_max_traces(n=1)
    def run(j, n):
        return codec._encode_canonical(codec.canonicalize(j, "reference", n), "reference", n)

    fn = jax.jit(run)
    for n in (40, 60, 80):  # lengths change, shapes do not
        fn(jnp.asarray(clip), n)


def test_merged_moments_equal_the_statistics_of_the_whole():
    from bmocap_jax.features import normalization as norm

    rng = np.random.default_rng(4)
    parts = [rng.normal(loc=3.0, scale=0.1, size=(n, 263)).astype(np.float32)
             for n in (1, 40, 0, 257)]
    merged = norm.merge_moments(norm.feature_moments(p) for p in parts)
    whole = np.concatenate(parts)
    assert merged["count"] == len(whole)
    np.testing.assert_allclose(merged["mean"], whole.astype(np.float64).mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(merged["m2"] / len(whole), whole.astype(np.float64).var(axis=0),
                               rtol=1e-9)
    # HumanML3D's rule, written out: per-dimension mean, std averaged within each feature group
    from bmocap_jax.features.humanml3d import LAYOUT

    std = whole.astype(np.float64).std(axis=0)
    for sl in LAYOUT.groups().values():
        std[sl] = std[sl].mean()
    mean, got_std = norm.group_averaged_stats_from_moments(merged)
    np.testing.assert_allclose(mean, whole.astype(np.float64).mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(got_std, std, rtol=1e-6)
