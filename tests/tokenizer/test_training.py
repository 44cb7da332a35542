"""Tokenizer training: loss parts, no retracing, bit-identical resume, mixing, init-from."""

import json
from functools import partial

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax.configs import tokenizer as tc
from bmocap_jax.data import toy
from bmocap_jax.infra import sharding
from bmocap_jax.infra.logging import read_jsonl
from bmocap_jax.stages import tokenizer as driver
from bmocap_jax.tokenizer import losses, steps

TINY = [
    "model.width=16",
    "model.code_dim=8",
    "model.num_codes=32",
    "model.depth=1",
    "data.batch_size=4",
    "data.window=32",
    "run.log_every=1",
    "run.checkpoint_every=3",
    "optim.warmup_steps=2",
]


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn")
    toy.write_toy_dataset(root, clips=14, seed=9, holdout=(), progress=False)
    return root


def test_smooth_l1_and_loss_parts_by_hand():
    pred = jnp.array([0.0, 0.5, 3.0])
    np.testing.assert_allclose(losses.smooth_l1(pred, jnp.zeros(3)), [0.0, 0.125, 2.5])
    recon = jnp.zeros((2, 4, 263))
    target = jnp.zeros((2, 4, 263)).at[0, :, 4:67].set(0.5).at[1, :, 0].set(2.0)
    total, parts = losses.vq_loss(recon, target, jnp.array(0.3), alpha=0.5, beta=0.02,
                                  window_weights=jnp.array([1.0, 3.0]))
    rec0 = 63 * 0.125 / 263  # window 0: ric half-errors
    rec1 = 1.5 / 263  # window 1: one dim off by 2 -> 1.5
    np.testing.assert_allclose(parts["recon_per_window"], [rec0, rec1], rtol=1e-6)
    np.testing.assert_allclose(parts["recon_loss"], (rec0 + 3 * rec1) / 4, rtol=1e-6)
    np.testing.assert_allclose(
        parts["position_loss"], 0.125 / 4, rtol=1e-6
    )  # only window 0 has ric error
    np.testing.assert_allclose(
        total, parts["recon_loss"] + 0.5 * parts["position_loss"] + 0.02 * 0.3, rtol=1e-6
    )


def test_learning_rate_schedule_warmup_and_milestones():
    sched = steps.learning_rate_schedule(
        tc.OptimConfig(lr=2e-4, warmup_steps=1000, milestones=(5000,), milestone_fractions=(),
                       gamma=0.05),
        total_steps=20_000,
    )
    np.testing.assert_allclose(sched(0), 2e-4 / 1000, rtol=1e-6)
    np.testing.assert_allclose(sched(999), 2e-4, rtol=1e-6)
    np.testing.assert_allclose(sched(4999), 2e-4, rtol=1e-6)
    np.testing.assert_allclose(sched(5000), 1e-5, rtol=1e-5)


def test_many_milestones_are_padded_and_all_count():
    optim = tc.OptimConfig(lr=1.0, warmup_steps=0, milestones=(10, 20, 30, 40, 50),
                           milestone_fractions=(), gamma=0.5)
    values = steps.schedule_values(optim, 100)
    assert values["milestones"].shape == (8,)  # padded to a multiple of 4 with unreached steps
    sched = steps.learning_rate_schedule(optim, 100)
    for step, rate in ((9, 1.0), (10, 0.5), (35, 0.125), (99, 1 / 32)):
        assert float(sched(step)) == rate


@pytest.mark.parametrize("total", [3_000, 500_000])
def test_milestone_fraction_scales_with_the_run(total):
    """The paper preset decays at 2/3 of whatever run.steps is (T2M-GPT's 200k of 300k), so a
    500k run spends 1/3 at the low rate, not 3/5; absolute milestones stay available."""
    optim = tc.PAPER.optim
    sched = steps.learning_rate_schedule(optim, total)
    cut = round(total * 2 / 3)
    np.testing.assert_allclose(sched(cut - 1), optim.lr, rtol=1e-6)
    np.testing.assert_allclose(sched(cut), optim.lr * optim.gamma, rtol=1e-5)
    t2mgpt = tc.apply_overrides(tc.PAPER, ["optim.milestone_fractions=[]",
                                           "optim.milestones=[200000]"]).optim
    both = steps.learning_rate_schedule(t2mgpt, total)
    expected = optim.lr * (optim.gamma if total > 200_000 else 1.0)
    np.testing.assert_allclose(both(total - 1), expected, rtol=1e-5)


def test_train_step_compiles_once_and_codebook_outside_optimizer():
    cfg = tc.get_config("cpu_small", TINY)
    model = steps.build_model(cfg.model, cfg.quantizer)
    tx = steps.make_optimizer(cfg.optim, cfg.run.steps)
    state = steps.init_state(model, tx, 0, 32)
    assert "codebook" not in jax.tree_util.tree_structure(state.params).__repr__()

    @chex.assert_max_traces(n=1)
    def step(s, b):
        return steps.train_step(s, b, model=model, tx=tx, loss=cfg.loss, seed=0)

    fn = jax.jit(step)
    rng = np.random.default_rng(0)
    for _ in range(3):
        batch = {
            "features": jnp.asarray(rng.normal(size=(4, 32, 263)), jnp.float32),
            "source": jnp.array([0, 1, 0, 1]),
        }
        state, metrics = fn(state, batch)
    assert int(state.step) == 3
    assert bool(state.collections["codebook"]["quantizer"]["initialized"])
    assert float(metrics["synthetic_share"]) == 0.5
    assert np.isfinite(float(metrics["loss"]))


def test_runs_differing_in_seed_steps_or_lr_share_one_program():
    a = tc.get_config("cpu_small", TINY + ["run.steps=4"])
    b = tc.get_config("cpu_small", TINY + ["run.steps=9", "run.seed=5", "optim.lr=3e-3",
                                           "optim.warmup_steps=3", "optim.milestones=[2]"])
    fn = driver.jitted_step(a, 1)
    assert driver.jitted_step(b, 1) is fn
    other_model = tc.get_config("cpu_small", TINY + ["model.num_codes=16"])
    assert driver.jitted_step(other_model, 1) is not fn
    model = steps.build_model(b.model, b.quantizer)
    own = steps.init_state(model, steps.make_optimizer(b.optim, 9), 5, 32)
    # fresh states: one compiled init for both configs, the seed an argument
    chex.assert_trees_all_equal(driver.fresh_state(b), own)
    compiled = steps._fresh_state._cache_size()
    assert not np.array_equal(driver.fresh_state(a).params["encoder"]["model_0"]["kernel"],
                              own.params["encoder"]["model_0"]["kernel"])  # seed 123, not 5
    assert steps._fresh_state._cache_size() == compiled
    fresh = partial(driver.fresh_state, b)
    reference = jax.jit(lambda s, x: steps.train_step(  # the schedule and seed compiled in
        s, x, model=model, tx=steps.make_optimizer(b.optim, 9), loss=b.loss, seed=5,
        schedule=steps.learning_rate_schedule(b.optim, 9)))
    rng = np.random.default_rng(1)
    batches = [{"features": jnp.asarray(rng.normal(size=(4, 32, 263)), jnp.float32),
                "source": jnp.array([0, 1, 0, 1])} for _ in range(4)]
    mesh = sharding.make_mesh(1)
    put = partial(jax.device_put, device=sharding.replicated(mesh))  # as the driver places them
    shared = put(fresh())
    programs = fn._cache_size()  # other tests may have run this model already
    for batch in batches:
        placed = sharding.put_batch(batch, mesh)
        fn(put(fresh()), placed, put(driver.run_values(a)))  # another run's values
        shared, got = fn(shared, placed, put(driver.run_values(b)))
        own, want = reference(own, batch)
        np.testing.assert_allclose(got["lr"], want["lr"], rtol=1e-6)
    assert fn._cache_size() <= programs + 1  # one program for both runs
    # warm-up 1/3, 2/3, then x 0.2 from the milestone at step 2 on: the fourth step's rate
    np.testing.assert_allclose(float(got["lr"]), 3e-3 * 0.2, rtol=1e-6)
    chex.assert_trees_all_close(shared.params, own.params, atol=1e-6)


def test_resume_is_bit_identical(toy_root, tmp_path):
    cfg = tc.get_config("cpu_small", TINY + ["run.steps=6", "data.ratio=1:0"])
    straight = driver.train(cfg, tmp_path / "straight", toy_root, progress=False)
    driver.train(cfg, tmp_path / "split", toy_root, progress=False, max_steps=3)
    resumed = driver.train(cfg, tmp_path / "split", toy_root, progress=False)
    assert resumed["resumed_from"].endswith("step 3")
    a = driver.load_tokenizer(tmp_path / "straight").variables
    b = driver.load_tokenizer(tmp_path / "split").variables
    chex.assert_trees_all_equal(a, b)
    assert straight["last"]["loss"] == resumed["last"]["loss"]
    log = read_jsonl(tmp_path / "split" / driver.LOG)
    assert [r["step"] for r in log] == [1, 2, 3, 4, 5, 6]  # no duplicated lines after resuming
    run = json.loads((tmp_path / "split" / "run.json").read_text())
    assert run["seed"] == cfg.run.seed and "jax" in run["versions"]


def test_mixing_ratio_and_per_source_losses(toy_root, synthetic_root, tmp_path):
    cfg = tc.get_config("cpu_small", TINY + ["run.steps=3", "data.ratio=1:2", "data.batch_size=6"])
    out = driver.train(cfg, tmp_path / "mix", toy_root, synthetic_root, progress=False)
    log = read_jsonl(tmp_path / "mix" / driver.LOG)
    shares = [r["synthetic_share"] for r in log]
    assert shares == [pytest.approx(2 / 3)] * 3
    assert out["last"]["recon_loss_real"] > 0 and out["last"]["recon_loss_synthetic"] > 0
    with pytest.raises(Exception, match="synthetic"):
        driver.train(cfg, tmp_path / "nosyn", toy_root, None, progress=False)


def test_init_from_keeps_the_codebook(toy_root, tmp_path):
    cfg = tc.get_config("cpu_small", TINY + ["run.steps=3", "data.ratio=1:0"])
    driver.train(cfg, tmp_path / "a", toy_root, progress=False)
    before = driver.load_tokenizer(tmp_path / "a").variables["codebook"]["quantizer"]
    cfg2 = tc.apply_overrides(cfg, ["run.steps=1", "optim.lr=0.0", "quantizer.mu=1.0"])
    driver.train(cfg2, tmp_path / "b", toy_root, init_from=tmp_path / "a", progress=False)
    after = driver.load_tokenizer(tmp_path / "b").variables["codebook"]["quantizer"]
    # with mu = 1 the EMA statistics cannot move, so any change would be a re-initialisation
    np.testing.assert_array_equal(after["ema_sum"], before["ema_sum"])
    np.testing.assert_array_equal(
        after["codewords"][after["ema_count"] >= 1], before["codewords"][before["ema_count"] >= 1]
    )
    bad = tc.apply_overrides(cfg, ["model.num_codes=64"])
    with pytest.raises(Exception, match="num_codes"):
        driver.train(bad, tmp_path / "c", toy_root, init_from=tmp_path / "a", progress=False)
