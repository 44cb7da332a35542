"""Trajectory recovery: integration against the codec, model masking, training, resume, recovery."""

from __future__ import annotations

import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax.cli.main import main as cli_main
from bmocap_jax.configs import trajectory as tc
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import toy
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.features.normalization import Normalizer
from bmocap_jax.infra.logging import read_jsonl
from bmocap_jax.stages import trajectory as driver
from bmocap_jax.synthesis import trajectory as traj

TINY = [
    "model.width=32", "model.depth=1", "model.heads=2", "model.mlp_dim=64", "model.head_hidden=32",
    "data.batch_size=8", "data.min_window=16", "data.max_window=64", "optim.warmup_steps=10",
    "run.log_every=1", "run.checkpoint_every=1000",
]


def numpy_integration(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Independent reference of recover_root_rot_pos: half-angle a[t] = sum of rates before t,
    step t = row t-1's XZ velocity rotated by -2a[t] about +Y, accumulated; y = height."""
    f = np.asarray(f, np.float64)
    a = np.concatenate([[0.0], np.cumsum(f[:-1, 0])])
    heading = np.stack([np.cos(a), np.zeros_like(a), np.sin(a), np.zeros_like(a)], axis=-1)
    vx = np.concatenate([[0.0], f[:-1, 1]])
    vz = np.concatenate([[0.0], f[:-1, 2]])
    c, s = np.cos(2 * a), np.sin(2 * a)
    step = np.stack([vx * c - vz * s, np.zeros_like(vx), vx * s + vz * c], axis=-1)
    pos = np.cumsum(step, axis=0)
    pos[:, 1] = f[:, 3]
    return heading, pos


@pytest.fixture(scope="module")
def toy_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy_traj")
    toy.write_toy_dataset(
        root, clips=28, seed=2, progress=False
    )  # test: walk, jumping jacks, lunge, turn
    return root


# the short training run of `trained`; the resume test reuses it (and so its compiled step)
TRAINED = TINY + [
    "run.steps=300",
    "optim.lr=3e-3",
    "run.log_every=50",
    "data.min_window=32",
    "data.max_window=128",
]


def _train_args(data, workdir, sets):
    return ["trajectory", "train", "--data", str(data), "--workdir", str(workdir)] + [
        a for s in sets for a in ("--set", s)
    ]


@pytest.fixture(scope="module")
def trained(toy_root, tmp_path_factory):
    """A tiny model trained briefly, through the CLI, on the toy train split."""
    workdir = tmp_path_factory.mktemp("traj_run")
    assert cli_main(_train_args(toy_root, workdir, TRAINED)) == 0
    return workdir, driver.load_trajectory_model(workdir)


def _small_model(causal=False):
    model = traj.TrajectoryTransformer(
        width=16, depth=2, heads=2, mlp_dim=32, head_hidden=8, dropout=0.0, causal=causal
    )
    params = model.init(jax.random.key(0), jnp.zeros((1, 8, traj.BODY_DIM)))["params"]
    # the head's last layer starts at zero; perturb it so outputs depend on the inputs
    params = jax.tree_util.tree_map_with_path(
        lambda p, x: (
            x + 0.1 * jax.random.normal(jax.random.key(1), x.shape)
            if "head_out" in jax.tree_util.keystr(p)
            else x
        ),
        params,
    )
    return model, params


def test_integrate_trajectory_matches_codec_and_released_joints(humanml3d_samples, toy_root):
    for clip_id in ("000000", "012314"):
        feats = layout.load_features(humanml3d_samples, clip_id)
        joints = layout.load_joints(humanml3d_samples, clip_id)
        heading, pos = traj.integrate_trajectory(jnp.asarray(feats))
        ref_heading, ref_pos = numpy_integration(feats)
        np.testing.assert_allclose(np.asarray(heading), ref_heading, atol=1e-5)
        np.testing.assert_allclose(np.asarray(pos), ref_pos, atol=1e-4)
        np.testing.assert_allclose(
            np.asarray(pos), np.asarray(codec.decode(feats))[:, 0], atol=1e-6
        )
        np.testing.assert_allclose(
            np.asarray(pos), joints[:, 0], atol=1e-4
        )  # released new_joints root
        assert (
            abs(feats[0, 0]) > 5 * np.abs(feats[1:5, 0]).max()
        )  # the reference row-0 yaw jump is there
    feats = layout.load_features(toy_root, "000000")  # a walk
    _, pos = traj.integrate_trajectory(jnp.asarray(feats))
    np.testing.assert_allclose(
        np.asarray(pos), layout.load_joints(toy_root, "000000")[:, 0], atol=1e-5
    )
    assert np.linalg.norm(np.asarray(pos)[-1, [0, 2]]) > 1.0  # it actually travels


def test_assemble_and_relative_velocity_inputs():
    rng = np.random.default_rng(0)
    f = rng.normal(size=(2, 5, 263)).astype(np.float32)
    out = np.asarray(traj.assemble_features(jnp.asarray(f[..., :4]), jnp.asarray(f[..., 4:])))
    np.testing.assert_array_equal(out, f)
    rel = np.asarray(traj.relative_velocity_body(jnp.asarray(f[..., 4:])))
    vel = f[..., 193:259].reshape(2, 5, 22, 3)
    np.testing.assert_allclose(
        rel[..., 189:255].reshape(2, 5, 22, 3), vel - vel[..., :1, :], atol=1e-6
    )
    np.testing.assert_array_equal(rel[..., :189], f[..., 4:193])
    np.testing.assert_array_equal(rel[..., 255:], f[..., 259:])
    norm = Normalizer.create(rng.normal(size=263), rng.uniform(0.5, 2, size=263))
    x = np.asarray(traj.model_inputs(jnp.asarray(f[..., 4:]), norm, True, ("foot_contact",)))
    assert (x[..., 255:] == 0).all() and np.abs(x[..., :255]).sum() > 0


def test_body_inputs_are_translation_invariant():
    """A walk and the same body motion with its pelvis held at the origin (XZ) give equal model
    inputs except the foot contacts, and only the root features tell them apart."""
    clip = toy.make_clip(0, 0, family="walk")
    joints = clip.joints
    still = joints - joints[:, :1] * np.array([1.0, 0.0, 1.0], np.float32)
    fa, fb = np.asarray(codec.encode(joints)), np.asarray(codec.encode(still))
    ra = np.asarray(traj.relative_velocity_body(jnp.asarray(fa[:, 4:])))
    rb = np.asarray(traj.relative_velocity_body(jnp.asarray(fb[:, 4:])))
    np.testing.assert_allclose(ra[:, :255], rb[:, :255], atol=2e-4)
    assert np.abs(fa[:, 193:259] - fb[:, 193:259]).max() > 0.01  # the raw local velocities differ
    assert np.abs(fa[:, 1:3]).sum() > 10 * np.abs(fb[:, 1:3]).sum()


def test_padded_batch_equals_single_clips_and_causal_mask():
    model, params = _small_model()
    norm = Normalizer.identity()
    rng = np.random.default_rng(1)
    clips = [rng.normal(size=(n, traj.BODY_DIM)).astype(np.float32) for n in (7, 12)]
    padded = np.zeros((2, 16, traj.BODY_DIM), np.float32)
    padded[1, 12:] = 55.0  # garbage in the padding must not leak into valid rows
    mask = np.zeros((2, 16), bool)
    for i, c in enumerate(clips):
        padded[i, : len(c)] = c
        mask[i, : len(c)] = True
    out = np.asarray(traj.predict_root(params, padded, mask, model=model, normalizer=norm))
    assert out.shape == (2, 16, 4)
    for i, c in enumerate(clips):
        alone = np.asarray(traj.predict_root(params, c[None], None, model=model, normalizer=norm))[
            0
        ]
        np.testing.assert_allclose(out[i, : len(c)], alone, atol=1e-5)
        assert (out[i, len(c):] == 0).all()
    assert np.abs(out[0, :7]).max() > 1e-3
    # causal: rows <= t do not depend on rows > t; bidirectional: they do
    cmodel, _ = _small_model(causal=True)
    x = clips[1][None]
    y = x.copy()
    y[:, 8:] += 1.0
    a = np.asarray(traj.predict_root(params, x, None, model=cmodel, normalizer=norm))
    b = np.asarray(traj.predict_root(params, y, None, model=cmodel, normalizer=norm))
    np.testing.assert_allclose(a[:, :8], b[:, :8], atol=1e-6)
    assert np.abs(a[:, 8:] - b[:, 8:]).max() > 1e-4
    c = np.asarray(traj.predict_root(params, y, None, model=model, normalizer=norm))
    assert (
        np.abs(
            c[:, :8]
            - np.asarray(traj.predict_root(params, x, None, model=model, normalizer=norm))[:, :8]
        ).max()
        > 1e-4
    )


def test_root_loss_by_hand():
    norm = Normalizer.create(np.zeros(263), np.full(263, 2.0))
    target = np.zeros((1, 3, 4), np.float32)
    target[0, :, 1] = 0.1  # walking +0.1 m/frame along heading x
    pred = np.zeros((1, 3, 4), np.float32)  # normalised 0 = standing still
    mask = np.array([[True, True, False]])
    total, parts = traj.root_loss(jnp.asarray(pred), jnp.asarray(target), jnp.asarray(mask), norm,
                                  kind="l1", trajectory_weight=2.0)
    # feature: |0 - 0.05| on one of 4 dims over the valid rows -> 0.05 / 4
    np.testing.assert_allclose(parts["feature_loss"], 0.05 / 4, rtol=1e-6)
    # positions of the target: 0, 0.1 (row 0's step lands on frame 1); mean over 2 valid rows
    np.testing.assert_allclose(parts["trajectory_loss_m"], 0.05, rtol=1e-4)
    np.testing.assert_allclose(total, 0.05 / 4 + 2 * 0.05, rtol=1e-4)


def test_short_training_beats_zero_velocity_on_held_out_clips(trained, toy_root):
    workdir, tm = trained
    result = driver.evaluate(tm, toy_root, "test")
    m, z = result["model"], result["zero_velocity"]
    assert result["clips"] == 4 and result["mean_true_path_m"] > 0.5
    # measured: planar 0.30 vs 0.50 m, final 0.73 vs 1.30 m, heading 2.4 vs 22 deg,
    # height 0.011 vs 0.081 m
    assert m["planar_error_m"] < 0.75 * z["planar_error_m"]
    assert m["final_planar_error_m"] < 0.75 * z["final_planar_error_m"]
    assert m["heading_error_deg"] < 0.5 * z["heading_error_deg"]
    assert m["height_error_m"] < 0.5 * z["height_error_m"]
    walk = result["planar_error_m_by_group"]["walk"]
    assert walk["model"] < 0.5 * walk["zero_velocity"]
    log = read_jsonl(workdir / driver.LOG)
    assert log[-1]["loss"] < 0.5 * log[0]["loss"]
    # the default inputs (root-relative velocities, no foot contacts) do not see the pelvis
    # translation: the walk re-encoded with its pelvis held still gives the same trajectory
    clips = [c for c in layout.load_split(toy_root, "test", joints=True).clips if c.group == "walk"]
    moving = driver.evaluate(tm, toy_root, clips=clips)
    pinned = driver.evaluate(tm, toy_root, clips=clips, pin_root="xz")
    assert pinned["pin_root"] == "xz"
    assert abs(pinned["model"]["planar_error_m"] - moving["model"]["planar_error_m"]) < 0.01
    assert pinned["zero_velocity"] == moving["zero_velocity"]
    # keeping the encoded yaw rate (the heading is translation-invariant) leaves no heading error
    kept = driver.evaluate(
        tm, toy_root, clips=clips, pin_root="xz", replace=("root_linear_velocity", "root_height")
    )
    assert kept["model"]["heading_error_deg"] < 0.1 < moving["model"]["heading_error_deg"]


def test_resume_is_bit_identical(toy_root, tmp_path):
    cfg = tc.get_config("cpu_small", TRAINED)  # resume at step 2 of 4 on the 300-step schedule
    straight = driver.train(cfg, tmp_path / "straight", toy_root, progress=False, max_steps=4)
    driver.train(cfg, tmp_path / "split", toy_root, progress=False, max_steps=2)
    resumed = driver.train(cfg, tmp_path / "split", toy_root, progress=False, max_steps=4)
    assert resumed["resumed_from"].endswith("step 2")
    a = driver.load_trajectory_model(tmp_path / "straight")
    b = driver.load_trajectory_model(tmp_path / "split")
    chex.assert_trees_all_equal(a.params, b.params)
    chex.assert_trees_all_equal(a.normalizer, b.normalizer)
    assert straight["last"]["loss"] == resumed["last"]["loss"]
    assert [r["step"] for r in read_jsonl(tmp_path / "split" / driver.LOG)] == [
        2,
        4,
    ]  # log_every 50 or the last
    # one compiled train step served every step of these runs (windows of varying length)
    step_fn = driver._jitted_step(
        cfg.model, cfg.loss, cfg.optim, cfg.run.steps, cfg.run.seed, jax.device_count()
    )
    assert step_fn._cache_size() == 1
    run = json.loads((tmp_path / "split" / "run.json").read_text())
    assert run["seed"] == cfg.run.seed and run["config"]["data"] == str(toy_root)
    bad = tc.apply_overrides(cfg, ["model.width=64"])
    with pytest.raises(Exception, match="width"):
        driver.train(bad, tmp_path / "split", toy_root, progress=False)


def test_recover_trajectory_layout_and_no_recompile(trained, toy_root):
    workdir, tm = trained
    feats = [layout.load_features(toy_root, i) for i in ("000000", "000001", "000002")]
    n = min(f.shape[0] for f in feats)
    full = np.stack([f[:n] for f in feats])
    mask = np.ones(full.shape[:2], bool)
    mask[2, n - 10:] = False
    out = traj.recover_trajectory(tm, full, mask)
    assert out.shape == full.shape and out.dtype == np.float32
    np.testing.assert_array_equal(out[..., 4:], full[..., 4:])  # body untouched
    assert (out[2, n - 10:, :4] == 0).all()
    alone = tm.predict_root(full[1:2, :, 4:])
    np.testing.assert_allclose(out[1, :, :4], alone[0], atol=1e-5)
    assert np.abs(out[0, :, :4] - full[0, :, :4]).max() > 0  # root replaced
    from_body = traj.recover_trajectory(tm, full[..., 4:], mask)
    np.testing.assert_allclose(from_body, out, atol=1e-6)
    keep_yaw = traj.recover_trajectory(
        tm, full, mask, replace=("root_linear_velocity", "root_height")
    )
    np.testing.assert_array_equal(keep_yaw[:2, :, 0], full[:2, :, 0])
    np.testing.assert_allclose(keep_yaw[..., 1:4], out[..., 1:4], atol=1e-6)
    with pytest.raises(Exception, match="full"):
        traj.recover_trajectory(tm, full[..., 4:], replace=("root_height",))
    # lengths in one bucket and batch sizes in one power of two share one compiled program
    traj.recover_trajectory(tm, full[:, :40])
    size = traj.predict_root._cache_size()
    traj.recover_trajectory(tm, full[:, :50])
    traj.recover_trajectory(tm, full[1:, :61])
    traj.recover_trajectory(tm, full[:, :33])
    assert traj.predict_root._cache_size() == size + 1  # only B=2 (power of two) is new


def test_cli_eval_and_recover(trained, toy_root, tmp_path, capsys):
    work, _ = trained
    assert (
        cli_main(_train_args(toy_root, work, TRAINED)) == 2
    )  # a second run without --resume is refused
    assert (
        cli_main(_train_args(toy_root, tmp_path / "new", TRAINED) + ["--resume"]) == 2
    )  # nothing to resume
    out = tmp_path / "eval.json"
    assert (
        cli_main(
            ["trajectory", "eval", "--workdir", str(work), "--split", "test", "--out", str(out)]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "| model |" in text and "zero-velocity (training-mean height)" in text
    result = json.loads(out.read_text())
    assert result["clips"] == 4 and result["data"] == str(
        toy_root
    )  # --data defaults to the training data
    assert result["model"]["planar_error_m"] < result["zero_velocity"]["planar_error_m"]
    feats = layout.load_features(toy_root, "000003")
    np.save(tmp_path / "body.npy", feats[:, 4:])
    assert (
        cli_main(
            [
                "trajectory",
                "recover",
                "--workdir",
                str(work),
                str(tmp_path / "body.npy"),
                str(tmp_path / "o.npy"),
            ]
        )
        == 0
    )
    rec = np.load(tmp_path / "o.npy")
    assert rec.shape == feats.shape
    np.testing.assert_array_equal(rec[:, 4:], feats[:, 4:])
    assert cli_main(["trajectory", "eval", "--workdir", str(tmp_path / "nothing")]) == 2
