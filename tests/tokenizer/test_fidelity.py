"""Tokenizer fidelity: T2M-GPT's normalisation rule, the source-weighting options and the
named reconstruction errors, against hand computations and closed forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax.configs import tokenizer as tc
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import text_motion as tm
from bmocap_jax.errors import ConfigError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.stages import tokenizer as driver
from bmocap_jax.tokenizer import losses
from bmocap_jax.tokenizer.quantizer import EMAQuantizer

# ------------------------------------------------------------------------------------------
# 1. normalisation


def test_evaluator_statistics_follow_t2mgpt_rule_on_the_shipped_mean_std(humanml3d_samples):
    """Root [0:4] and foot contacts [259:263]: Std / 5; every other channel and the mean as
    shipped (the rule of the text-to-motion meta files)."""
    mean = np.load(humanml3d_samples / "Mean.npy")
    std = np.load(humanml3d_samples / "Std.npy")
    norm, record = driver.normalizer_for(humanml3d_samples, tc.PAPER.data)
    got = np.asarray(norm.std)
    for i in range(263):
        expected = std[i] / 5.0 if (i < 4 or i >= 259) else std[i]
        assert got[i] == pytest.approx(expected, rel=1e-6), i
    np.testing.assert_array_equal(np.asarray(norm.mean), mean)
    assert record["mode"] == "evaluator" and record["source"].startswith("derived")
    assert record["fingerprint"] == norm.fingerprint()
    plain, rec = driver.normalizer_for(humanml3d_samples, tc.DataConfig(normalization="dataset"))
    np.testing.assert_array_equal(np.asarray(plain.std), std)
    assert rec["mode"] == "dataset"


def test_meta_files_are_used_as_they_are_and_recorded(humanml3d_samples, tmp_path):
    meta = tmp_path / "meta"
    meta.mkdir()
    mean = np.linspace(-1, 1, 263).astype(np.float32)
    std = np.linspace(0.1, 2, 263).astype(np.float32)
    np.save(meta / "mean.npy", mean)
    np.save(meta / "std.npy", std)
    norm, record = driver.normalizer_for(humanml3d_samples, tc.DataConfig(meta=str(meta)))
    np.testing.assert_array_equal(np.asarray(norm.mean), mean)
    np.testing.assert_array_equal(np.asarray(norm.std), std)  # no second division
    assert record["source"] == "meta files" and record["path"] == str(meta)
    with pytest.raises(ConfigError, match="data.meta"):
        driver.normalizer_for(
            humanml3d_samples, tc.DataConfig(normalization="dataset", meta=str(meta))
        )


# ------------------------------------------------------------------------------------------
# 2. source weighting


def test_source_weights_closed_forms():
    source = jnp.array([0, 1, 1, 1, 0, 1])  # 2 real, 4 synthetic
    rec, lat = losses.source_weights(source, "balanced", 1.0, 1.0)
    np.testing.assert_allclose(rec, lat)
    np.testing.assert_allclose(rec, [1.5, 0.75, 0.75, 0.75, 1.5, 0.75])  # 6 / (2 x n_s)
    assert float(jnp.sum(rec[source == 0])) == pytest.approx(float(jnp.sum(rec[source == 1])))
    rec, lat = losses.source_weights(jnp.array([1, 1, 1]), "balanced", 1.0, 1.0)
    np.testing.assert_allclose(rec, 1.0)  # one source present: equal weights
    rec, lat = losses.source_weights(source, "reconstruction", 2.0, 0.5)
    np.testing.assert_allclose(rec, [2.0, 0.5, 0.5, 0.5, 2.0, 0.5])
    assert lat is None
    rec, lat = losses.source_weights(source, "all", 2.0, 0.5)
    np.testing.assert_allclose(rec, [2.0, 0.5, 0.5, 0.5, 2.0, 0.5])
    np.testing.assert_allclose(lat, np.array([2.0, 0.5, 0.5, 0.5, 2.0, 0.5]) * 6 / 6.0)
    rec, lat = losses.source_weights(source, "latents", 3.0, 0.0)
    np.testing.assert_allclose(rec, 1.0)
    np.testing.assert_allclose(lat, [3.0, 0, 0, 0, 3.0, 0])  # mean 1
    assert tuple(losses.WEIGHTINGS) == tc.WEIGHTINGS


def test_reconstruction_gradient_follows_the_window_weights():
    """d total / d recon of a window is its weight / sum of weights times the unweighted
    gradient; 'latents' and 'balanced' with one source leave the reconstruction unweighted."""
    rng = np.random.default_rng(0)
    target = jnp.asarray(rng.normal(size=(4, 8, 263)), jnp.float32)
    recon = target + jnp.asarray(rng.normal(size=(4, 8, 263)) * 0.3, jnp.float32)
    source = jnp.array([0, 1, 0, 1])

    def grad_of(weights):
        return jax.grad(lambda r: losses.vq_loss(r, target, 0.0, window_weights=weights)[0])(
            recon
        )

    unit = grad_of(jnp.ones(4)) * 4  # each window's gradient at weight 1 of a total of 1
    for weighting in ("reconstruction", "all", "latents", "balanced"):
        rec, _ = losses.source_weights(source, weighting, 3.0, 1.0)
        g = grad_of(rec)
        expected = unit * (np.asarray(rec) / float(np.sum(rec)))[:, None, None]
        np.testing.assert_allclose(g, expected, rtol=1e-5, atol=1e-9)


def test_commitment_gradient_and_ema_follow_the_latent_weights():
    """commit = sum_i w_i |z_i - q_i|^2 / (sum w x D): its gradient on z_i is
    2 w_i (z_i - q_i) / (sum w x D); the EMA sums are the w-weighted sums per code."""
    rng = np.random.default_rng(1)
    z = jnp.asarray(rng.normal(size=(2, 5, 3)), jnp.float32)
    w = jnp.asarray(np.array([[2.0] * 5, [0.5] * 5]), jnp.float32)
    q = EMAQuantizer(num_codes=4, code_dim=3, mu=0.9, reset_threshold=0.0)
    variables = q.init({"params": jax.random.key(0)}, z)
    # one training call initialises the codebook from the first latents; the second is measured
    (_, _), upd = q.apply(variables, z, train=True, step=jnp.int32(0), latent_weights=w,
                          rngs={"quantizer": jax.random.key(3)}, mutable=["codebook"])
    variables = {**variables, **upd}
    book = np.asarray(variables["codebook"]["codewords"])

    def commit(zz):
        (_, aux), _ = q.apply(variables, zz, train=True, step=jnp.int32(1), latent_weights=w,
                              rngs={"quantizer": jax.random.key(4)}, mutable=["codebook"])
        return aux["commit_loss"]

    flat = np.asarray(z).reshape(-1, 3)
    idx = np.argmin(((flat[:, None] - book[None]) ** 2).sum(-1), axis=1)
    wf = np.asarray(w).reshape(-1)
    diff = flat - book[idx]
    expected = np.sum(wf[:, None] * diff**2) / (wf.sum() * 3)
    assert float(commit(z)) == pytest.approx(expected, rel=1e-5)
    grad = np.asarray(jax.grad(commit)(z)).reshape(-1, 3)
    np.testing.assert_allclose(grad, 2 * wf[:, None] * diff / (wf.sum() * 3), rtol=1e-5,
                               atol=1e-8)
    (_, _), upd = q.apply(variables, z, train=True, step=jnp.int32(1), latent_weights=w,
                          rngs={"quantizer": jax.random.key(4)}, mutable=["codebook"])
    sums = np.zeros((4, 3))
    np.add.at(sums, idx, wf[:, None] * flat)
    old = np.asarray(variables["codebook"]["ema_sum"])
    np.testing.assert_allclose(upd["codebook"]["ema_sum"], 0.9 * old + 0.1 * sums, rtol=1e-5,
                               atol=1e-7)


def test_zero_weight_latents_leave_the_codebook_as_if_absent():
    """With synthetic weight 0 under 'latents', a mixed batch updates the codebook exactly as
    the batch of its real windows alone at the same weight (initialisation, EMA and resets):
    latent weights have mean 1, so the real latents weigh 2 here."""
    rng = np.random.default_rng(2)
    real = rng.normal(size=(2, 6, 3)).astype(np.float32)
    syn = rng.normal(size=(2, 6, 3)).astype(np.float32) + 5.0
    mixed = jnp.asarray(np.concatenate([real, syn]))
    _, lat = losses.source_weights(jnp.array([0, 0, 1, 1]), "latents", 1.0, 0.0)
    np.testing.assert_allclose(lat, [2.0, 2.0, 0.0, 0.0])
    weights = jnp.broadcast_to(lat[:, None], (4, 6))
    q = EMAQuantizer(num_codes=8, code_dim=3, mu=0.9, reset_threshold=0.5)
    variables = q.init({"params": jax.random.key(0), "quantizer": jax.random.key(0)}, mixed)
    a, b = dict(variables), dict(variables)
    for step in range(3):
        kw = dict(train=True, step=jnp.int32(step), rngs={"quantizer": jax.random.key(step)},
                  mutable=["codebook"])
        (_, _), ua = q.apply(a, mixed, latent_weights=weights, **kw)
        (_, _), ub = q.apply(b, jnp.asarray(real), latent_weights=weights[:2], **kw)
        a, b = {**a, **ua}, {**b, **ub}
    for name in ("codewords", "ema_sum", "ema_count"):
        np.testing.assert_allclose(a["codebook"][name], b["codebook"][name], rtol=1e-6,
                                   atol=1e-7, err_msg=name)


# ------------------------------------------------------------------------------------------
# 3. named reconstruction errors


class FirstRowYaw:
    """A stand-in tokenizer whose reconstruction adds `delta` radians to the yaw rate of row 0:
    every later frame, root path and body, is the truth turned by 2 x delta about the vertical
    axis through the start (the channel holds the half-angle of HumanML3D's yaw quaternion)."""

    downsampling = 4
    num_codes = 8

    def __init__(self, delta):
        self.delta = delta
        self.inputs = []

    def reconstruct_raw(self, features, mask):
        self.inputs.extend(
            np.asarray(f)[np.asarray(m)] for f, m in zip(features, mask) if np.any(m)
        )
        out = np.array(features, copy=True)
        out[:, 0, 0] += self.delta
        return out, np.zeros((features.shape[0], features.shape[1] // 4), np.int32)


def test_named_errors_of_a_first_row_heading_error_by_hand(toy_root):
    delta = 0.3
    result = driver.evaluate(FirstRowYaw(delta), toy_root, "all", batch_size=4)
    clips = layout.load_split(toy_root, "all").clips
    chord = 2 * np.sin(delta)  # |R(2 delta) p - p| / |p| for a horizontal p
    glob, aligned, fde, frames = 0.0, 0.0, [], 0
    for c in clips:
        n = (c.num_frames // 4) * 4
        joints = np.asarray(codec.decode(c.features[:n]), np.float64)
        start = joints[0, 0] * np.array([1, 0, 1])  # the turn is about the start's vertical
        xz = (joints - start)[..., [0, 2]]
        glob += chord * np.linalg.norm(xz[1:], axis=-1).sum()
        body = (joints - joints[:, :1])[..., [0, 2]]
        aligned += chord * np.linalg.norm(body[1:], axis=-1).sum()
        fde.append(chord * np.linalg.norm(xz[-1, 0]))
        frames += n
    assert result["mpjpe_global_mm"] == pytest.approx(glob / (frames * 22) * 1000, rel=1e-3)
    assert result["mpjpe_mm"] == result["mpjpe_global_mm"]
    assert result["mpjpe_root_aligned_mm"] == pytest.approx(aligned / (frames * 22) * 1000,
                                                            rel=1e-3)
    assert result["mpjpe_true_root_mm"] == pytest.approx(0.0, abs=1e-3)  # only the root was off
    assert result["root_fde_mm"] == pytest.approx(np.mean(fde) * 1000, rel=1e-3)
    assert result["mpjpe_global_mm"] > 5 * result["mpjpe_root_aligned_mm"]


def test_evaluation_crops_are_the_protocols_and_each_is_reconstructed_alone(toy_root):
    loaded = layout.load_split(toy_root, "all", captions=True)
    items = tm.build_eval_items(loaded.clips)
    features = {c.id: c.features for c in loaded.clips}
    crops = driver.evaluation_crops(items, features, seed=7)
    source = tm.TextMotionEvalSource(items, features, None, None, None, seed=7, repeat=0)
    for i, (item, crop) in enumerate(zip(items, crops)):
        offset, m = source.crop(i)
        assert crop.shape[0] == m and m % 4 == 0 and 40 - 4 <= m < 200
        np.testing.assert_array_equal(crop, features[item.clip_id][item.start + offset:][:m])
    stand_in = FirstRowYaw(0.0)
    result = driver.evaluate(stand_in, toy_root, "all", batch_size=3, crops="eval", seed=7)
    assert result["crops"] == "eval" and result["clips"] == len(items)
    assert result["frames"] == sum(c.shape[0] for c in crops)
    assert len(stand_in.inputs) == len(crops)
    for got, crop in zip(stand_in.inputs, crops):  # the tokenizer saw each crop on its own
        np.testing.assert_array_equal(got, crop)
    assert result["mpjpe_global_mm"] == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ConfigError, match="crops"):
        driver.evaluate(stand_in, toy_root, "all", crops="middle")
