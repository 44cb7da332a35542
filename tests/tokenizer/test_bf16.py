"""bfloat16 compute mode of the VQ-VAE: float32 params, optimizer state and codebook; bf16
convolutions; a float32 quantizer and loss; a train step close to the float32 one."""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax.traverse_util import flatten_dict

from bmocap_jax.configs import tokenizer as tc
from bmocap_jax.errors import ConfigError
from bmocap_jax.tokenizer import steps
from bmocap_jax.tokenizer.quantizer import EMAQuantizer
from tests.bf16_checks import F32, LOSS_RTOL, assert_step_close, float_dtypes

TINY = ["model.width=16", "model.code_dim=8", "model.num_codes=16", "model.depth=1"]
WINDOW = 16


def _cfg(dtype: str) -> tc.TokenizerConfig:
    return tc.apply_overrides(tc.CPU_SMALL, [*TINY, f"model.compute_dtype={dtype}"])


def _model(dtype: str):
    cfg = _cfg(dtype)
    return cfg, steps.build_model(cfg.model, cfg.quantizer)



def test_params_optimizer_state_and_codebook_stay_float32():
    cfg, model = _model("bfloat16")
    assert model.dtype == jnp.bfloat16
    tx = steps.make_optimizer(cfg.optim, 100)
    state = jax.eval_shape(lambda: steps.init_state(model, tx, 0, WINDOW))
    assert float_dtypes(state.params) == {F32}
    assert float_dtypes(state.opt_state) == {F32}
    assert float_dtypes(state.collections["codebook"]) == {F32}


def test_convolutions_run_in_bf16_and_the_quantizer_and_outputs_in_float32():
    _, model = _model("bfloat16")
    x = jnp.zeros((2, WINDOW, 263), jnp.float32)

    def run():
        variables = model.init({"params": jax.random.key(0)}, x)
        return model.apply(variables, x, train=True, mutable=["codebook", "intermediates"],
                           capture_intermediates=True, rngs={"quantizer": jax.random.key(1)})

    (recon, aux), updates = jax.eval_shape(run)
    inter = {"/".join(k): v for k, v in flatten_dict(updates["intermediates"]).items()}
    assert recon.dtype == jnp.float32 and aux["commit_loss"].dtype == jnp.float32
    assert inter["encoder/__call__"][0].dtype == jnp.bfloat16  # the latents
    assert inter["encoder/model_0/__call__"][0].dtype == jnp.bfloat16
    assert inter["decoder/model_2_0/model_0/conv1/__call__"][0].dtype == jnp.bfloat16
    assert inter["decoder/__call__"][0].dtype == jnp.bfloat16  # cast to float32 by the VQVAE
    q = inter["quantizer/__call__"][0][0]
    assert q.dtype == jnp.bfloat16  # quantised latents go on to the decoder in bf16 ...
    assert float_dtypes(updates["codebook"]) == {F32}  # ... while the EMA state is float32


def _dot_operandfloat_dtypes(jaxpr) -> set:
    """The operand dtypes of every dot_general in a (closed) jaxpr, sub-jaxprs (scan) included."""
    out = set()
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            out.update(v.aval.dtype for v in eqn.invars)
        for value in eqn.params.values():
            sub = getattr(value, "jaxpr", value)  # a ClosedJaxpr holds its Jaxpr
            if hasattr(sub, "eqns"):
                out |= _dot_operandfloat_dtypes(sub)
    return out


def test_the_code_search_is_float32_whatever_the_latents_dtype():
    quantizer = EMAQuantizer(num_codes=16, code_dim=8, chunk_size=8)  # two chunks: a scan
    variables = {"codebook": {
        "codewords": jax.random.normal(jax.random.key(1), (16, 8)),
        "ema_sum": jnp.zeros((16, 8)), "ema_count": jnp.zeros((16,)),
        "initialized": jnp.ones((), bool),
    }}
    z = (jax.random.normal(jax.random.key(0), (64, 8)) * 3.0).astype(jnp.bfloat16)
    search = lambda v, z: quantizer.apply(v, z, method=EMAQuantizer.quantize)  # noqa: E731
    assert _dot_operandfloat_dtypes(jax.make_jaxpr(search)(variables, z).jaxpr) == {F32}
    np.testing.assert_array_equal(search(variables, z), search(variables, z.astype(jnp.float32)))
    train = lambda v, z: quantizer.apply(  # noqa: E731
        v, z[None], train=True, mutable=["codebook"], rngs={"quantizer": jax.random.key(2)}
    )
    assert _dot_operandfloat_dtypes(jax.make_jaxpr(train)(variables, z).jaxpr) == {F32}


def test_a_bf16_train_step_is_close_to_the_float32_step():
    batch = {"features": jax.random.normal(jax.random.key(3), (4, WINDOW, 263)),
             "source": jnp.zeros((4,), jnp.int32)}
    cfg, model32 = _model("float32")
    tx = steps.make_optimizer(cfg.optim, 100)
    # params do not depend on the compute dtype: both modes start from this state
    state = jax.jit(lambda: steps.init_state(model32, tx, 0, WINDOW))()
    results = {}
    for dtype in ("float32", "bfloat16"):
        cfg, model = _model(dtype)
        step = jax.jit(partial(steps.train_step, model=model, tx=tx, loss=cfg.loss, seed=0))
        results[dtype] = jax.device_get(step(state, batch))
    assert_step_close(results)
    (_, m32), (n16, m16) = results["float32"], results["bfloat16"]
    assert float(m16["recon_loss"]) == pytest.approx(float(m32["recon_loss"]), rel=LOSS_RTOL)
    assert float_dtypes(n16.collections) == {F32}


def test_an_unknown_compute_dtype_is_refused():
    with pytest.raises(ConfigError, match=r"model\.compute_dtype must be one of 'float32', "
                                          r"'bfloat16', got 'float16'"):
        tc.apply_overrides(tc.CPU_SMALL, ["model.compute_dtype=float16"])
    cfg = tc.CPU_SMALL
    with pytest.raises(ConfigError, match="compute_dtype"):
        steps.build_model(dataclasses.replace(cfg.model, compute_dtype="fp16"), cfg.quantizer)
