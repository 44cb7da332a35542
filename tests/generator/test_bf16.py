"""bfloat16 compute mode of the text-to-motion transformer: float32 params and optimizer state,
bf16 blocks, float32 softmax and logits; a train step close to the float32 one."""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import pytest
from flax.traverse_util import flatten_dict

from bmocap_jax.configs import generator as gc
from bmocap_jax.configs import tokenizer as tc
from bmocap_jax.configs import trajectory as trc
from bmocap_jax.errors import ConfigError
from bmocap_jax.generator import gpt, steps
from tests.bf16_checks import BF16, F32, assert_step_close, float_dtypes
from tests.generator.test_steps import TINY, _batch

BF16_TINY = dataclasses.replace(TINY, compute_dtype="bfloat16")



def test_the_compute_dtype_is_not_part_of_a_models_identity():
    """A float32 run (saved before the field existed, too) resumes or fine-tunes in bfloat16;
    a change of size still does not; every config refuses another dtype."""
    from bmocap_jax.configs import base as config_base
    from bmocap_jax.errors import ConfigError

    for module in (gc, tc, trc):
        saved = config_base.to_dict(module.get_config("cpu_small"))
        del saved["model"]["compute_dtype"]
        bf16 = module.get_config("cpu_small", ["model.compute_dtype=bfloat16"])
        config_base.check_same_model(saved, bf16, "W")
        saved["model"][next(iter(saved["model"]))] = -7  # another model
        with pytest.raises(ConfigError, match="differs from the requested"):
            config_base.check_same_model(saved, bf16, "W")
        with pytest.raises(ConfigError, match="compute_dtype"):
            module.get_config("cpu_small", ["model.compute_dtype=float16"])


def test_params_and_optimizer_state_stay_float32_and_sizes_ignore_the_dtype():
    model = steps.build_model(BF16_TINY)
    assert model.dtype == BF16
    assert steps.gpt_config(BF16_TINY) == steps.gpt_config(TINY)  # sizes only
    tx = steps.make_optimizer(gc.OptimConfig())
    state = jax.eval_shape(lambda: steps.init_state(model, tx, 0))
    assert float_dtypes(state.params) == {F32} and float_dtypes(state.opt_state) == {F32}
    shape = partial(jax.tree.map, lambda a: a.shape)
    assert shape(state.params) == shape(gpt.param_shapes(steps.build_model(TINY)))


def test_blocks_run_in_bf16_and_logits_are_float32():
    model = steps.build_model(BF16_TINY)
    clip = jnp.zeros((2, TINY.clip_dim), jnp.float32)
    idx = jnp.zeros((2, 4), jnp.int32)

    def run():
        params = gpt.init_params(model, jax.random.key(0))
        return model.apply({"params": params}, clip, idx, capture_intermediates=True,
                           mutable=["intermediates"])

    logits, inter = jax.eval_shape(run)
    inter = {"/".join(k): v for k, v in flatten_dict(inter["intermediates"]).items()}
    assert logits.dtype == F32
    base = "trans_base/blocks_0"
    assert inter[f"{base}/attn/query/__call__"][0].dtype == BF16
    assert inter[f"{base}/mlp_0/__call__"][0].dtype == BF16
    assert inter[f"{base}/__call__"][0][0].dtype == BF16  # the residual stream
    assert inter["trans_head/head/__call__"][0].dtype == BF16  # cast to float32 on the way out

    cache = gpt.init_cache(model, 2)
    step_logits, _ = jax.eval_shape(
        lambda: model.apply({"params": gpt.init_params(model, jax.random.key(0))}, idx[:, 0], clip,
                            jnp.int32(0), cache, method=gpt.Text2MotionTransformer.step)
    )
    assert step_logits.dtype == F32 and step_logits.shape == (2, TINY.num_codes + 1)


def test_the_attention_softmax_is_float32():
    model = steps.build_model(BF16_TINY)
    clip = jnp.zeros((2, TINY.clip_dim), jnp.float32)
    idx = jnp.zeros((2, 4), jnp.int32)
    params = jax.eval_shape(lambda: gpt.init_params(model, jax.random.key(0)))
    jaxpr = jax.make_jaxpr(lambda p: model.apply({"params": p}, clip, idx))(params)
    # jax.nn.softmax reduces with reduce_max and reduce_sum: every such reduction is float32
    reductions = [e for e in jaxpr.jaxpr.eqns if e.primitive.name in ("reduce_max", "reduce_sum")]
    assert reductions and {e.invars[0].aval.dtype for e in reductions} == {F32}
    assert any(e.outvars[0].aval.dtype == BF16 for e in jaxpr.jaxpr.eqns)


def test_a_bf16_train_step_is_close_to_the_float32_step():
    batch = _batch(5)
    tx = steps.make_optimizer(gc.OptimConfig(milestones=()))
    state = jax.jit(lambda: steps.init_state(steps.build_model(TINY), tx, 0))()
    out = {}
    for cfg in (TINY, BF16_TINY):
        step = jax.jit(partial(steps.train_step, model=steps.build_model(cfg), tx=tx, seed=0,
                               pkeep=0.5))
        out[cfg.compute_dtype] = jax.device_get(step(state, batch))
    assert_step_close(out)


def test_an_unknown_compute_dtype_is_refused():
    with pytest.raises(ConfigError, match=r"model\.compute_dtype must be one of 'float32', "
                                          r"'bfloat16', got 'float16'"):
        gc.apply_overrides(gc.CPU_SMALL, ["model.compute_dtype=float16"])
    with pytest.raises(ConfigError, match="compute_dtype"):
        steps.build_model(dataclasses.replace(TINY, compute_dtype="half"))
