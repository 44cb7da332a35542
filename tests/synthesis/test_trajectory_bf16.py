"""bfloat16 compute mode of the trajectory transformer: float32 params and outputs, bf16 blocks,
float32 softmax; a train step close to the float32 one."""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import pytest
from flax.traverse_util import flatten_dict

from bmocap_jax.configs import trajectory as tc
from bmocap_jax.errors import ConfigError
from bmocap_jax.features.normalization import Normalizer
from bmocap_jax.synthesis import trajectory as traj
from bmocap_jax.synthesis import trajectory_steps as tsteps
from tests.bf16_checks import BF16, F32, assert_step_close, float_dtypes

TINY = dataclasses.replace(tc.CPU_SMALL.model, width=16, depth=1, heads=2, mlp_dim=32,
                           head_hidden=16)
T = 16



def test_params_and_outputs_are_float32_and_blocks_bf16():
    model = traj.build_model(dataclasses.replace(TINY, compute_dtype="bfloat16"))
    assert model.dtype == BF16
    body, mask = jnp.zeros((2, T, traj.BODY_DIM)), jnp.ones((2, T), bool)

    def run():
        params = model.init({"params": jax.random.key(0)}, body)["params"]
        out, inter = model.apply({"params": params}, body, mask, capture_intermediates=True,
                                 mutable=["intermediates"])
        return params, out, inter

    params, out, inter = jax.eval_shape(run)
    inter = {"/".join(k): v for k, v in flatten_dict(inter["intermediates"]).items()}
    assert float_dtypes(params) == {F32} and out.dtype == F32
    assert inter["block_0/attn/__call__"][0].dtype == BF16
    assert inter["block_0/mlp_in/__call__"][0].dtype == BF16
    assert inter["head_out/__call__"][0].dtype == BF16  # cast to float32 on the way out
    # the attention's softmax reductions are float32
    jaxpr = jax.make_jaxpr(lambda p: model.apply({"params": p}, body, mask))(params).jaxpr
    sub = [e for e in jaxpr.eqns if e.primitive.name == "reduce_max"]
    assert sub and {e.invars[0].aval.dtype for e in sub} == {F32}


def test_a_bf16_train_step_is_close_to_the_float32_step():
    """Two steps, so that the zero-initialised head has moved and the loss sees the model."""
    cfg = tc.CPU_SMALL
    feats = jax.random.normal(jax.random.key(3), (2, T, 263)) * 0.1
    batch = {"features": feats, "mask": jnp.arange(T)[None] < jnp.array([[T], [10]])}
    norm = Normalizer(mean=jnp.zeros((263,)), std=jnp.ones((263,)))
    tx = tsteps.make_optimizer(dataclasses.replace(cfg.optim, lr=1e-2, warmup_steps=0), 100)
    state = jax.jit(lambda: tsteps.init_state(traj.build_model(TINY), tx, 0, T))()
    out = {}
    for dtype in ("float32", "bfloat16"):
        model = traj.build_model(dataclasses.replace(TINY, compute_dtype=dtype))
        step = jax.jit(partial(tsteps.train_step, model=model, tx=tx, loss=cfg.loss, seed=0))
        out[dtype] = jax.device_get(step(step(state, batch, norm)[0], batch, norm))
    assert_step_close(out)


def test_an_unknown_compute_dtype_is_refused():
    with pytest.raises(ConfigError, match=r"model\.compute_dtype must be one of"):
        tc.apply_overrides(tc.CPU_SMALL, ["model.compute_dtype=float64"])
    with pytest.raises(ConfigError, match="compute_dtype"):
        traj.build_model(dataclasses.replace(TINY, compute_dtype="float64"))
