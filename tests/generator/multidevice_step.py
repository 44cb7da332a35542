"""Run in a subprocess with 4 fake CPU devices: the sharded generator step on 1 and 4 devices.

Prints one JSON line: the losses of each run and the max difference of their parameters.
"""

import json

import jax
import numpy as np

from bmocap_jax.configs import generator as gc
from bmocap_jax.generator import steps
from bmocap_jax.infra import sharding
from bmocap_jax.stages import generator as driver

MODEL = gc.ModelConfig(num_codes=16, embed_dim=32, clip_dim=8, block_size=9, num_layers=1, n_head=2)
OPTIM = gc.OptimConfig(lr=1e-3, milestones=())


def batch(step: int) -> dict:
    r = np.random.default_rng(step)
    lengths = r.integers(1, MODEL.block_size - 1, 8)
    tokens = np.full((8, MODEL.block_size), MODEL.num_codes + 1, np.int32)
    for i, n in enumerate(lengths):
        tokens[i, :n] = r.integers(0, MODEL.num_codes, n)
        tokens[i, n] = MODEL.num_codes
    return {
        "text_feature": r.normal(size=(8, MODEL.clip_dim)).astype(np.float32),
        "tokens": tokens,
        "length": lengths.astype(np.int32),
    }


def main() -> None:
    assert jax.device_count() == 4, jax.devices()
    out, params = {}, {}
    for n in (1, 4):
        mesh = sharding.make_mesh(n)
        fn = driver._jitted_step(MODEL, OPTIM, 0.5, 7, n)
        state = jax.device_put(
            steps.init_state(steps.build_model(MODEL), steps.make_optimizer(OPTIM), 7),
            sharding.replicated(mesh),
        )
        losses = []
        for s in range(4):
            state, m = fn(state, sharding.put_batch(batch(s), mesh))
            jax.block_until_ready(m)
            losses.append(float(m["loss"]))
        out[f"losses_{n}"] = losses
        params[n] = state.params
    diffs = jax.tree.map(
        lambda a, b: float(np.abs(np.asarray(a) - np.asarray(b)).max()), params[1], params[4]
    )
    out["max_param_diff"] = max(jax.tree.leaves(diffs))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
