"""The Akhter & Black check (17 joints) against an independent NumPy port, its invariances, and
the HumanML3D-22 adapter on the shared clips."""

from __future__ import annotations

import jax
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


@pytest.fixture(scope="module")
def uncalibrated(prior):
    return pr.with_check_mode(prior, "uncalibrated")


def _flags13(flags16: np.ndarray) -> np.ndarray:
    """The adapter's 13 flags from the 17-joint flags, collars valid by rule."""
    out = flags16[:, [b if b >= 0 else 0 for b in pr.LIMB_TO_PRIOR_BONE]].copy()
    out[:, list(pr.COLLAR_BONES)] = True
    return out


def test_default_check_passes_most_real_frames(prior, clip_joints):
    assert prior.check_mode == pr.DEFAULT_CHECK_MODE == "calibrated"
    for clip, joints in clip_joints.items():
        flags = np.asarray(pr.check_humanml22(prior, joints))
        assert (flags.sum(1) == 13).mean() >= 0.8, clip  # real human poses
        assert flags[:, list(pr.COLLAR_BONES)].all()  # collars valid by rule


def test_foot_planes_exist_exactly_where_the_shin_was_seen(np_prior):
    # The prior stores a foot plane only for shin bins in the shin's occupancy mask.
    for shin, foot in ((6, 7), (9, 10)):
        stored = np.isfinite(np_prior.sep_plane[foot]).all(-1)
        np.testing.assert_array_equal(stored, np_prior.angle_sprd[shin])


def test_calibration_matches_numpy_reference(prior, np_prior, real_poses):
    poses, _ = real_poses
    p17 = np.asarray(pr.humanml_to_prior17(poses)).astype(np.float64)
    offsets = np.asarray(prior.knee_offset, np.float64)
    ref = np.stack([
        numpy_prior.is_valid(numpy_prior.calibrate_pose(p.T, np_prior, offsets), np_prior)
        for p in p17
    ])
    np.testing.assert_array_equal(np.asarray(pr.check_humanml22(prior, poses)), _flags13(ref))


def test_calibration_moves_straight_shins_into_the_prior(prior, np_prior, clip_joints):
    """Straight legs (thigh-shin angle under 20 degrees) of the kick clip: uncalibrated, most
    shin bins lie outside the prior's shin occupancy (so their feet have no plane); calibrated,
    they lie inside and the feet pass."""
    kick = clip_joints["000000"]
    p17 = np.asarray(pr.humanml_to_prior17(kick)).astype(np.float64)
    offsets = np.asarray(prior.knee_offset, np.float64)
    seen = {False: [], True: []}
    straight = []
    for p in p17:
        for calibrated in seen:
            pose = numpy_prior.calibrate_pose(p.T, np_prior, offsets) if calibrated else p.T
            bins = {}
            numpy_prior.is_valid(pose, np_prior, bins)
            seen[calibrated].append([
                np_prior.angle_sprd[cell][int(bins[shin][0]), int(bins[shin][1])]
                for shin, cell in ((10, 6), (14, 9))
            ])
        angles = []
        for hip, knee, ankle in ((9, 10, 11), (13, 14, 15)):
            thigh, shin = p[hip] - p[knee], p[knee] - p[ankle]
            cos = thigh @ shin / np.linalg.norm(thigh) / np.linalg.norm(shin)
            angles.append(np.degrees(np.arccos(cos)))
        straight.append(angles)
    straight = np.asarray(straight) < 20.0
    before, after = np.asarray(seen[False]), np.asarray(seen[True])
    assert straight.sum(0).min() > 50
    assert before[straight].mean() < 0.3 and after[straight].mean() > 0.95
    feet = list(pr.FOOT_BONES)
    cal = np.asarray(pr.check_humanml22(prior, kick))[:, feet]
    raw = np.asarray(pr.check_humanml22(pr.with_check_mode(prior, "uncalibrated"), kick))[:, feet]
    assert raw[straight].mean() < 0.3 and cal[straight].mean() > 0.95


def test_modes_differ_only_at_the_legs(prior, real_poses):
    poses, _ = real_poses
    flags = {m: np.asarray(pr.check_humanml22(pr.with_check_mode(prior, m), poses))
             for m in pr.CHECK_MODES}
    legs = list(pr.SHIN_BONES + pr.FOOT_BONES)
    rest = [b for b in range(13) if b not in legs]
    for mode in pr.CHECK_MODES:
        np.testing.assert_array_equal(flags[mode][:, rest], flags["uncalibrated"][:, rest])
    assert flags["no-feet"][:, list(pr.FOOT_BONES)].all()
    shins = list(pr.SHIN_BONES)
    np.testing.assert_array_equal(flags["no-feet"][:, shins], flags["uncalibrated"][:, shins])
    assert (flags["calibrated"] != flags["uncalibrated"])[:, legs].any()
    with pytest.raises(ValueError, match="check_mode"):
        pr.with_check_mode(prior, "auto")


def _turn_lower_legs(joints: np.ndarray, np_prior, offsets) -> np.ndarray:
    """HumanML3D joints with each ankle and foot turned at the knee by the NumPy reference."""
    q = joints[..., list(bones.REFLECT)].astype(np.float64)
    out = q.copy()
    for t, pose in enumerate(q[:, list(pr.HUMANML_TO_PRIOR)]):
        moved = numpy_prior.calibrate_pose(pose.T, np_prior, offsets).T
        out[t, [8, 11, 7, 10]] = moved[[11, 12, 15, 16]]  # r ankle, r foot, l ankle, l foot
    return out[..., list(bones.REFLECT)].astype(np.float32)


def test_estimate_knee_offset_recovers_an_injected_offset(prior, np_prior, clip_joints):
    kick = clip_joints["000000"]
    base = pr.estimate_knee_offset(prior, kick)
    # Where the default constants come from (their comment): this clip's straight knees.
    np.testing.assert_allclose(np.degrees(base), pr.HUMANML_KNEE_OFFSET_DEG, atol=0.05)
    extra = np.radians([4.0, -3.0])
    moved = _turn_lower_legs(kick, np_prior, -extra)  # raises each frontal angle by `extra`
    np.testing.assert_allclose(pr.estimate_knee_offset(prior, moved), base + extra, atol=5e-3)
    recalibrated = pr.with_calibration(prior, knee_offset=base + extra)
    np.testing.assert_array_equal(
        np.asarray(pr.check_humanml22(recalibrated, moved))[:, list(pr.FOOT_BONES)],
        np.asarray(pr.check_humanml22(prior, kick))[:, list(pr.FOOT_BONES)],
    )


def test_estimates_reject_bad_input(prior, clip_joints):
    with pytest.raises(DataError, match=r"joints: shape \(4, 21, 3\)"):
        pr.estimate_knee_offset(prior, np.zeros((4, 21, 3), np.float32))
    bad = clip_joints["000000"][:3].copy()
    bad[1, 4, 0] = np.nan
    with pytest.raises(DataError, match="joints: expected finite"):
        pr.estimate_collar_range(prior, bad)
    with pytest.raises(DataError, match="no straight-knee frame for the right leg"):
        pr.estimate_knee_offset(prior, clip_joints["012314"])  # tennis: knees always bent
    with pytest.raises(ValueError, match="max_flexion_deg"):
        pr.estimate_knee_offset(prior, clip_joints["000000"], max_flexion_deg=0.0)
    with pytest.raises(ValueError, match="knee_offset"):
        pr.with_calibration(prior, knee_offset=[0.1])
    with pytest.raises(ValueError, match="collar_half_angle"):
        pr.with_calibration(prior, collar_half_angle=[0.1, np.inf])


def test_collar_range_rule(prior, real_poses):
    poses, _ = real_poses
    axis, half = pr.estimate_collar_range(prior, poses)
    # Where the default cones come from (their comment): the shared clips.
    np.testing.assert_allclose(axis, np.asarray(prior.collar_axis), atol=1e-3)
    np.testing.assert_allclose(np.degrees(half), pr.HUMANML_COLLAR_HALF_ANGLE_DEG, atol=0.1)
    flags = np.asarray(pr.check_humanml22(prior, poses, collar_rule="range"))
    assert flags[:, list(pr.COLLAR_BONES)].all()
    # A collar 2 degrees inside its cone passes, 2 degrees outside fails.
    for side in range(2):
        centre = np.asarray(prior.collar_axis[side], np.float64)
        normal = np.cross(centre, [0.0, 1.0, 0.0])
        normal /= np.linalg.norm(normal)
        half = float(np.arccos(prior.collar_cos[side]))
        for margin, inside in ((-2.0, True), (2.0, False)):
            d = np.tile(centre, (2, 1))
            d[side] = numpy_prior.rotate(normal, half + np.radians(margin), centre)
            got = np.asarray(pr._collar_in_range(prior, d.astype(np.float32)))
            assert bool(got[side]) is inside


def test_humanml_spine3_head_and_collar_occupancy(uncalibrated, clip_joints):
    tennis = clip_joints["012314"]
    spine3 = np.asarray(pr.check_humanml22(uncalibrated, tennis, head_bone="spine3"))
    assert int((spine3.sum(1) == 13).sum()) == 158  # 93%: the facts' table (uncalibrated)
    assert spine3[:, 0].all()
    occ = np.asarray(pr.check_humanml22(uncalibrated, tennis, collar_rule="occupancy"))
    np.testing.assert_array_equal(
        occ[:, [0, 2, 3, 5, 6, 7, 8, 9, 10, 11, 12]],
        np.asarray(pr.check_humanml22(uncalibrated, tennis))[
            :, [0, 2, 3, 5, 6, 7, 8, 9, 10, 11, 12]
        ],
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
    poses, _ = real_poses
    poses = poses[::2][:128]  # with the noisy copies, one batch bucket (256) for every check
    rng = np.random.default_rng(4)
    noisy = np.concatenate([poses, poses + rng.normal(0, 0.05, poses.shape).astype(np.float32)])
    dirs, _ = jax.jit(bones.to_local)(noisy, prior.frame_spec)
    for mode, rule in (("calibrated", "valid"), ("calibrated", "range"),
                       ("uncalibrated", "occupancy")):
        p = pr.with_check_mode(prior, mode)
        local = np.asarray(jax.jit(jax.vmap(lambda d, r=rule, p=p: pr.check_local(p, d, r)))(dirs))
        joint = np.asarray(pr.check_humanml22(p, noisy, collar_rule=rule))
        assert joint[len(poses):].mean() < 0.95  # the noise makes bones fail
        np.testing.assert_array_equal(local, joint, err_msg=f"{mode} {rule}")
