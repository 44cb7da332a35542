"""The Akhter & Black check (17 joints) against an independent NumPy port, its invariances, and
the HumanML3D-22 adapter on the shared clips."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bmocap_jax.errors import DataError
from bmocap_jax.skeleton import bones
from bmocap_jax.stages import pose_prior as prior_data
from bmocap_jax.synthesis import prior as pr
from tests.synthesis import numpy_prior

TESTED = [b for b in range(16) if b not in pr.TORSO_BONES]
SECOND_LEVEL = [3, 6, 10, 11, 14, 15]


@pytest.fixture(scope="module")
def s1(pose_prior_dir):
    return prior_data.load_test_pose(pose_prior_dir)


@pytest.fixture(scope="module")
def perturbed(s1):
    rng = np.random.default_rng(7)
    return s1[None] + rng.normal(0.0, 1.5, (400, 17, 3))


def _np_flags(poses17: np.ndarray, np_prior) -> np.ndarray:
    return numpy_prior.is_valid_many(np.swapaxes(poses17, 1, 2), np_prior)


def test_s1_and_static_pose_all_valid(prior, np_prior, s1, pose_prior_dir):
    static = prior_data.load_static_pose(pose_prior_dir)
    flags = np.asarray(pr.check_akhter17(prior, np.stack([s1, static])))
    assert flags.shape == (2, 16) and flags.all()
    assert numpy_prior.is_valid(s1.T, np_prior).all()


def test_matches_numpy_port_on_random_perturbations(prior, np_prior, perturbed):
    ref = _np_flags(perturbed, np_prior)
    got = np.asarray(pr.check_akhter17(prior, perturbed.astype(np.float32)))
    # The perturbations exercise both outcomes of every tested bone.
    assert 0.05 < ref[:, TESTED].mean(0).min() and ref[:, TESTED].mean(0).max() <= 1.0
    assert ref[:, SECOND_LEVEL].mean() < 0.6
    np.testing.assert_array_equal(got, ref)
    assert got[:, list(pr.TORSO_BONES)].all()


def test_matches_numpy_port_on_humanml3d_frames(prior, np_prior, real_poses):
    poses, _ = real_poses
    p17 = np.asarray(pr.humanml_to_prior17(poses))
    ref = _np_flags(p17.astype(np.float64), np_prior)
    got = np.asarray(pr.check_akhter17(prior, p17))
    np.testing.assert_array_equal(got, ref)


def test_nan_feet_valid_unless_plane_missing(prior, np_prior, perturbed):
    poses = perturbed[:200].copy()
    poses[:, [12, 16]] = np.nan
    got = np.asarray(pr.check_akhter17(prior, poses.astype(np.float32)))
    ref = _np_flags(poses, np_prior)
    np.testing.assert_array_equal(got, ref)
    # A NaN foot fails only where the shin's bin has no plane: so some fail, most pass.
    assert 0.0 < got[:, 11].mean() < 1.0
    clean = np.asarray(pr.check_akhter17(prior, perturbed[:200].astype(np.float32)))
    np.testing.assert_array_equal(got[:, :11], clean[:, :11])


def test_invariant_to_rotation_scale_translation(prior, s1, real_poses):
    poses, _ = real_poses
    sample = np.asarray(pr.humanml_to_prior17(poses[::4])).astype(np.float64)
    batch = np.concatenate([s1[None], sample])
    base = np.asarray(pr.check_akhter17(prior, batch.astype(np.float32)))
    rng = np.random.default_rng(3)
    for rotation in Rotation.random(3, random_state=11):
        scale = rng.uniform(0.2, 5.0)
        shift = rng.normal(0.0, 10.0, 3)
        moved = scale * rotation.apply(batch.reshape(-1, 3)).reshape(batch.shape) + shift
        flags = np.asarray(pr.check_akhter17(prior, moved.astype(np.float32)))
        assert (flags != base).mean() < 2e-3  # float32 bin edges: at most a stray flag
        np.testing.assert_array_equal(flags[0], base[0])


def test_reflection_breaks_second_level_bones(prior, s1):
    mirrored = s1 * np.array([1.0, 1.0, -1.0])
    flags = np.asarray(pr.check_akhter17(prior, mirrored[None]))[0]
    assert flags[[2, 5, 7, 9, 13]].all()  # first-level stay valid (measured in the facts)
    assert not flags[SECOND_LEVEL].any()


def test_leading_axes_and_jit(prior, perturbed):
    batch = perturbed[:12].reshape(3, 4, 17, 3).astype(np.float32)
    flags = np.asarray(pr.check_akhter17(prior, batch))
    assert flags.shape == (3, 4, 16)
    np.testing.assert_array_equal(
        flags.reshape(12, 16), np.asarray(pr.check_akhter17(prior, batch.reshape(12, 17, 3)))
    )


# --- HumanML3D adapter ---------------------------------------------------------------------


def test_humanml_scores_on_shared_clips(prior, clip_joints):
    flags = {c: np.asarray(pr.check_humanml22(prior, j)) for c, j in clip_joints.items()}
    full = {c: int((f.sum(1) == 13).sum()) for c, f in flags.items()}
    # Measured (and reproduced by the NumPy port): kick 18/116, tennis 151/170.
    assert full == {"000000": 18, "012314": 151}
    assert flags["000000"][:, [9, 12]].mean() < 0.35  # the kick's feet fail (NaN foot planes)
    assert flags["012314"][:, 1].all() and flags["012314"][:, 4].all()  # collars valid by rule


def test_humanml_spine3_head_and_collar_occupancy(prior, clip_joints):
    tennis = clip_joints["012314"]
    spine3 = np.asarray(pr.check_humanml22(prior, tennis, head_bone="spine3"))
    assert int((spine3.sum(1) == 13).sum()) == 158  # 93%: the facts' table
    assert spine3[:, 0].all()
    occ = np.asarray(pr.check_humanml22(prior, tennis, collar_rule="occupancy"))
    np.testing.assert_array_equal(
        occ[:, [0, 2, 3, 5, 6, 7, 8, 9, 10, 11, 12]],
        np.asarray(pr.check_humanml22(prior, tennis))[:, [0, 2, 3, 5, 6, 7, 8, 9, 10, 11, 12]],
    )
    assert occ[:, [1, 4]].mean() > 0.9


def test_humanml_needs_the_reflection(prior, clip_joints):
    tennis = clip_joints["012314"]
    mirrored = tennis * np.array([-1.0, 1.0, 1.0], np.float32)  # det -1: undoes the swap's effect
    flags = np.asarray(pr.check_humanml22(prior, mirrored))
    assert flags[:, [3, 6, 8, 11]].mean() < 0.2
    assert (flags.sum(1) == 13).mean() == 0.0


def test_humanml_score_invariant_to_yaw_and_translation(prior, clip_joints):
    tennis = clip_joints["012314"]
    rotation = Rotation.from_euler("y", 73.0, degrees=True)
    moved = rotation.apply(tennis.reshape(-1, 3)).reshape(tennis.shape) + np.array([1.0, 0.3, -2.0])
    a = np.asarray(pr.validity_score(prior, tennis))
    b = np.asarray(pr.validity_score(prior, moved.astype(np.float32)))
    assert (a != b).sum() <= 1


def test_frame_spec_matches_prior_static_bones(prior):
    spec = prior.frame_spec
    assert spec.rest.shape == (13, 3)
    np.testing.assert_allclose(
        np.asarray(spec.rest[3]), np.asarray(prior.static_bones[2])
    )  # B3 <- R-Uarm
    np.testing.assert_allclose(
        np.asarray(spec.rest[12]), np.asarray(prior.static_bones[14])
    )  # B12 <- L-Lleg
    assert not np.asarray(spec.rest)[[0, 1, 2, 4, 5, 7, 10]].any()


# --- loading and the fallback --------------------------------------------------------------


def test_missing_folder_and_files_raise(tmp_path, monkeypatch):
    monkeypatch.delenv(prior_data.ENV_VAR, raising=False)
    with pytest.raises(DataError, match="jointAngleModel_v2.mat and staticPose.mat"):
        prior_data.load_pose_prior()
    with pytest.raises(DataError, match="lacks jointAngleModel_v2.mat, staticPose.mat"):
        prior_data.load_pose_prior(tmp_path)
    with pytest.raises(DataError, match="does not exist"):
        prior_data.load_pose_prior(tmp_path / "nowhere")


def test_env_var_is_honoured(pose_prior_dir, monkeypatch, prior):
    monkeypatch.setenv(prior_data.ENV_VAR, str(pose_prior_dir))
    loaded = prior_data.resolve_prior("akhter-black")
    assert loaded.name == pr.AKHTER_BLACK
    np.testing.assert_array_equal(np.asarray(loaded.occupancy), np.asarray(prior.occupancy))


def test_loaded_tables(prior):
    occ = np.asarray(prior.occupancy)
    fractions = occ[[0, 2, 4, 5, 8]].mean(axis=(1, 2))
    np.testing.assert_allclose(fractions, [0.607, 0.606, 0.118, 0.450, 0.446], atol=1e-3)
    finite = np.asarray(prior.plane_ok)[[1, 3, 6, 7, 9, 10]].sum(axis=(1, 2))
    np.testing.assert_array_equal(finite, [4477, 4473, 3321, 1884, 3290, 1953])
    n = np.asarray(prior.plane)[..., :3][np.asarray(prior.plane_ok)]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-6)


def test_fallback_prior_is_explicit_and_behaves(prior):
    fb = prior_data.resolve_prior("fallback")
    assert fb.name == pr.FALLBACK and fb.name != prior.name
    for a, b in zip(
        (fb.occupancy, fb.plane, fb.plane_axes, fb.bounds),
        (prior.occupancy, prior.plane, prior.plane_axes, prior.bounds),
    ):
        assert a.shape == b.shape
    # A straight limb passes the bend limit, a limb folded by 170 degrees fails it.
    straight = np.array([[1.0, 0.0, 0.0]])
    folded = np.array([[np.cos(np.radians(170.0)), np.sin(np.radians(170.0)), 0.0]])
    bins = bones.angle_bins(np.array([[-0.7, -0.7, 0.1]]))
    for v, expected in ((straight, True), (folded, False)):
        ok = pr._second_level_ok(fb, 1, v, bins)
        assert bool(np.asarray(ok)[0]) is expected
    with pytest.raises(Exception, match="unknown prior"):
        prior_data.resolve_prior("guess")


def test_local_direction_form_equals_joint_form(prior, real_poses):
    import jax

    poses, _ = real_poses
    rng = np.random.default_rng(4)
    noisy = np.concatenate([poses, poses + rng.normal(0, 0.05, poses.shape).astype(np.float32)])
    dirs, _ = jax.jit(bones.to_local)(noisy, prior.frame_spec)
    for rule in pr.COLLAR_RULES:
        local = np.asarray(jax.jit(jax.vmap(lambda d, r=rule: pr.check_local(prior, d, r)))(dirs))
        joint = np.asarray(pr.check_humanml22(prior, noisy, collar_rule=rule))
        assert joint[len(poses):].mean() < 0.95  # the noise makes bones fail
        np.testing.assert_array_equal(local, joint)
