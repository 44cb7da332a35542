"""The synthesis pipeline and the sharded `bmocap synth` driver."""

import dataclasses
import json

import numpy as np
import pytest

from bmocap_jax.cli.main import main
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import toy
from bmocap_jax.errors import DataError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.skeleton import kinematics as kin
from bmocap_jax.skeleton import topology as topo
from bmocap_jax.stages import pose_prior, synth
from bmocap_jax.synthesis import pipeline
from bmocap_jax.synthesis.evolution import EvolutionParams

SMALL = synth.SynthConfig(
    synthesis=pipeline.SynthesisParams(
        multiplier=1.0, min_source_poses=6, max_source_poses=12, group_clips=3
    ),
    evolution=EvolutionParams(generations=2),
    shard_clips=3,
)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    toy.write_toy_dataset(root, clips=8, seed=3, holdout=(), progress=False)
    return root


@pytest.fixture(scope="module")
def prior(pose_prior_dir):
    return pose_prior.load_pose_prior(pose_prior_dir)


def test_scale_arithmetic():
    p = pipeline.SynthesisParams(multiplier=64.0)
    assert pipeline.motions_wanted(128, p) == 128  # 64 x 128 rows / 64 rows per motion
    frames = pipeline.source_frames(150, p)
    assert frames[0] == 0 and frames[-1] == 149 and len(frames) == np.ceil(2 * 150 / 11.0)
    assert len(pipeline.source_frames(20, p)) == 10  # at least min_source_poses
    assert len(pipeline.source_frames(5, p)) == 5  # capped by the clip


def test_synthesize_shapes_skeleton_and_still_root(source, prior):
    clips = [c.joints for c in layout.load_split(source, "all", joints=True).clips[:2]]
    out = pipeline.synthesize(
        pipeline_key(), clips, SMALL.synthesis, SMALL.evolution, prior, None, np.array([0, 1])
    )
    feats, joints = out["features"], out["new_joints"]
    assert feats.shape[1:] == (64, 263) and joints.shape[1:] == (64, 22, 3)
    assert feats.shape[0] >= sum(out["wanted"]) - 2  # ceil of halves may round the count
    np.testing.assert_allclose(joints, codec.decode(feats), atol=1e-6)
    lengths = np.asarray(kin.bone_lengths(joints))[..., 1:]
    np.testing.assert_allclose(
        lengths, np.broadcast_to(topo.TARGET_BONE_LENGTHS[1:], lengths.shape), atol=1e-5
    )
    # without trajectory recovery the pelvis stays put (SLERP around the first pose's root)
    assert np.abs(joints[:, :, 0, [0, 2]]).max() < 1e-4
    assert (out["start_score"] >= 0).all() and (out["start_score"] <= 13).all()


def pipeline_key():
    import jax

    return jax.random.key(0)


def test_recovered_trajectory_is_applied_consistently(source, prior):
    clips = [c.joints for c in layout.load_split(source, "all", joints=True).clips[:1]]

    def walk_forward(feats):  # a stand-in model: constant forward step, no turning
        out = np.array(feats, copy=True)
        out[..., 0] = 0.0
        out[..., 1] = 0.0
        out[..., 2] = 0.05  # metres per frame in the heading frame
        return out

    free = dataclasses.replace(SMALL.synthesis, max_stance_speed=0.0)  # the model as it is
    out = pipeline.synthesize(
        pipeline_key(), clips, free, SMALL.evolution, prior, walk_forward, np.array([0])
    )
    root = out["new_joints"][:, :, 0]
    step = np.linalg.norm(np.diff(root[:, :, [0, 2]], axis=1), axis=-1)
    np.testing.assert_allclose(step[:, 1:-1], 0.05, atol=2e-3)  # 1 m/s, as the model said
    # re-encoding made the local velocities agree with the new trajectory
    vel = out["features"][:, 1:-1, codec.LAYOUT.local_velocity].reshape(root.shape[0], -1, 22, 3)[
        :, :, 0
    ]
    np.testing.assert_allclose(np.linalg.norm(vel[..., [0, 2]], axis=-1), 0.05, atol=2e-3)
    # by default the stance foot (the lowest foot joint) is held to 0.1 m/s: 5 mm a frame
    held = pipeline.synthesize(
        pipeline_key(), clips, SMALL.synthesis, SMALL.evolution, prior, walk_forward, np.array([0])
    )["new_joints"]
    feet = held[:, :, list(topo.FOOT_JOINTS)]
    stance = np.argmin(feet[:, :-1, :, 1], axis=-1)
    steps = np.take_along_axis(np.diff(feet, axis=1), stance[..., None, None], axis=2)[:, :, 0]
    assert np.linalg.norm(steps[..., [0, 2]], axis=-1).max() < 0.1 / 20 + 1e-4


def test_sharded_run_resumes_to_the_same_bytes(source, prior, tmp_path):
    straight = tmp_path / "straight"
    summary = synth.synthesize_dataset(source, straight, SMALL, prior, progress=False)
    train = layout.read_split(source, "train")
    assert (
        summary["complete"] and summary["shards"] == -(-len(train) // 3) and summary["motions"] > 0
    )
    assert 0 < summary["retention"] <= 1 and len(summary["population_per_generation"]) == 3
    resumed = tmp_path / "resumed"
    partial = synth.synthesize_dataset(source, resumed, SMALL, prior, progress=False, max_shards=1)
    assert not partial["complete"] and partial["complete_shards"] == 1
    # an interrupted shard (clips written, manifest missing) is recomputed whole
    layout.write_clip(resumed, "syn_00001_0000", features=np.zeros((64, 263), np.float32))
    synth.synthesize_dataset(source, resumed, SMALL, prior, progress=False)
    for sub in ("new_joint_vecs", "new_joints"):
        a = sorted((straight / sub).iterdir())
        b = sorted((resumed / sub).iterdir())
        assert [p.name for p in a] == [p.name for p in b]
        assert all(x.read_bytes() == y.read_bytes() for x, y in zip(a, b))
    # a finished shard whose file went missing is found on resume and redone, to the same bytes
    lost = resumed / "new_joints" / "syn_00000_0000.npy"
    kept = lost.read_bytes()
    lost.unlink()
    again = synth.synthesize_dataset(source, resumed, SMALL, prior, progress=False)
    assert again["complete"] and again["redone_shards"] == [0] and lost.read_bytes() == kept
    prov = json.loads((straight / "provenance.json").read_text())
    assert prov["complete"] and prov["config"]["prior"] == prior.name
    with pytest.raises(DataError, match="other settings"):
        synth.synthesize_dataset(
            source, straight, dataclasses.replace(SMALL, seed=5), prior, progress=False
        )
    loaded = layout.load_split(straight, "all", joints=True)
    assert not loaded.problems and loaded.clips[0].features.shape == (64, 263)


def test_cli_requires_a_trajectory_choice(source, tmp_path, capsys):
    assert main(["synth", str(source), str(tmp_path / "o")]) == 2
    assert "--trajectory" in capsys.readouterr().err


def test_group_shards_hold_whole_groups():
    assert synth.group_shards(10, 3, 2) == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9]]
    assert synth.group_shards(5, 4, 1) == [[0, 1, 2, 3], [4]]
    np.testing.assert_array_equal(pipeline.clip_groups([0, 1, 2, 5, 6], 3), [0, 0, 0, 1, 2])


def test_trajectory_height_moves_every_joint(clip_joints):
    motions = np.stack([clip_joints["012314"][s : s + 65] for s in (0, 60)])
    feats = pipeline.encode_motions(motions, "reference")
    lift = 0.05 * np.sin(np.arange(64) / 5.0).astype(np.float32)

    def bob(f):  # a stand-in model: the encoded root, its height raised by lift(t)
        out = np.array(f, copy=True)
        out[..., 3] += lift
        return out

    moved = codec.decode(pipeline.features_with_trajectory(feats, bob, "reference", "trajectory"))
    kept = codec.decode(pipeline.features_with_trajectory(feats, bob, "reference", "ground"))
    np.testing.assert_allclose(kept, codec.decode(feats), atol=2e-5)
    step = np.asarray(moved - kept)
    # every joint moves by the same vertical amount, lift(t) up to the re-encoding's floor shift
    np.testing.assert_allclose(step[..., [0, 2]], 0.0, atol=2e-5)
    rise = step[..., 1] - step[:, :1, :1, 1]
    np.testing.assert_allclose(rise, np.broadcast_to((lift - lift[0])[None, :, None], rise.shape),
                               atol=2e-5)


def test_knees_calibrated_on_the_source_clips(source, prior, tmp_path, capsys):
    """The embedded skeleton's knees lie in the hip-ankle plane (two-bone IK), so its own
    offsets are a few degrees where the SMPL ones are 13-16; they are recorded with the run."""
    clips = layout.load_split(source, "train", joints=True).clips
    calibrated = synth.knee_calibration(prior, clips)
    own = np.degrees(np.asarray(calibrated.knee_offset))
    assert np.abs(own).max() < 4.0 and np.abs(np.degrees(np.asarray(prior.knee_offset))).min() > 10
    out = tmp_path / "syn"
    synth.synthesize_dataset(source, out, SMALL, prior, progress=False, max_shards=1,
                             calibrate_knees=True)
    config = json.loads((out / "provenance.json").read_text())["config"]
    np.testing.assert_allclose(config["knee_offset_deg"], own, atol=1e-3)
    assert config["check_mode"] == "calibrated"
    assert "knee calibration from the source clips" in capsys.readouterr().out


@pytest.mark.parametrize("ground", [True, False])
def test_block_features_is_the_three_steps_in_one_program(source, ground):
    """One compiled program for a block gives interpolate -> ground -> encode (to the last bit
    where XLA fuses the two alike; a float32 ulp where it does not)."""
    from bmocap_jax.synthesis import interpolation

    joints = layout.load_joints(source, layout.read_split(source, "all")[0])
    start = np.repeat(joints[:1], pipeline.MOTION_BLOCK, axis=0).astype(np.float32)
    end = joints[np.arange(pipeline.MOTION_BLOCK) % len(joints)].astype(np.float32)
    params = pipeline.SynthesisParams()
    fused = np.asarray(pipeline.block_features(
        start, end, params.frames, params.hierarchical, ground, params.mode))
    motions = interpolation.interpolate_pairs(start, end, params.frames, params.hierarchical)
    if ground:
        motions = interpolation.ground_each_frame(motions)
    steps = pipeline.encode_motions(np.asarray(motions), params.mode)
    assert fused.shape == (pipeline.MOTION_BLOCK, params.frames - 1, codec.FEATURE_DIM)
    np.testing.assert_allclose(fused, steps, rtol=1e-6, atol=1e-6)


def test_mean_std_are_those_of_every_written_clip(source, prior, tmp_path):
    """Finalize merges the shards' feature moments: the same Mean/Std as computing them over all
    the clips' files read back."""
    from bmocap_jax.features.normalization import group_averaged_stats

    out = tmp_path / "synth"
    summary = synth.synthesize_dataset(source, out, SMALL, prior, progress=False)
    assert summary["complete"] and summary["shards"] > 1
    ids = layout.read_split(out, "all")
    direct = group_averaged_stats(np.concatenate([layout.load_features(out, i) for i in ids]))
    mean, std = layout.load_mean_std(out)
    np.testing.assert_allclose(mean, direct[0], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(std, direct[1], rtol=1e-6, atol=1e-7)
