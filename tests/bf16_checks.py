"""What the bf16 tests of the tokenizer, generator and trajectory model check alike."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

F32, BF16 = jnp.dtype("float32"), jnp.dtype("bfloat16")
# one step from the same params and batch (measured: loss within 1e-6 to 8e-5 relative, gradient
# norm within 6e-4 to 3e-3); the bounds leave room for other shapes and seeds
LOSS_RTOL = 1e-2
GRAD_NORM_RTOL = 5e-2


def float_dtypes(tree) -> set:
    return {a.dtype for a in jax.tree.leaves(tree) if jnp.issubdtype(a.dtype, jnp.floating)}


def assert_step_close(results: dict) -> None:
    """results {'float32': (state, metrics), 'bfloat16': (state, metrics)} of one step each:
    close losses and gradient norms, a finite float32 state after the bf16 step."""
    (_, m32), (n16, m16) = results["float32"], results["bfloat16"]
    assert float(m16["loss"]) == pytest.approx(float(m32["loss"]), rel=LOSS_RTOL)
    assert np.isfinite(float(m16["grad_norm"])) and float(m16["grad_norm"]) > 0
    assert float(m16["grad_norm"]) == pytest.approx(float(m32["grad_norm"]), rel=GRAD_NORM_RTOL)
    assert all(np.all(np.isfinite(a)) for a in jax.tree.leaves(n16.params))
    assert float_dtypes(n16.params) == {F32} and float_dtypes(n16.opt_state) == {F32}
