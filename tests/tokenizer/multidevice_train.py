"""Run in a subprocess with 4 fake CPU devices: train a tiny tokenizer on 1 and on 4 devices.

Usage: python multidevice_train.py DATA_ROOT WORKDIR  (XLA_FLAGS must force 4 host devices).
Prints one JSON line: the final loss of each run and the max difference of their parameters.
"""

import json
import sys
from pathlib import Path

import jax
import numpy as np

from bmocap_jax.configs import tokenizer as tc
from bmocap_jax.stages import tokenizer as driver

TINY = [
    "model.width=16",
    "model.code_dim=8",
    "model.num_codes=32",
    "model.depth=1",
    "data.batch_size=8",
    "data.window=32",
    "run.log_every=1",
    "run.checkpoint_every=100",
    "optim.warmup_steps=2",
    "run.steps=6",
    "data.ratio=1:0",
]


def main() -> None:
    data, work = Path(sys.argv[1]), Path(sys.argv[2])
    assert jax.device_count() == 4, jax.devices()
    out = {}
    params = {}
    for n in (1, 4):
        cfg = tc.get_config("cpu_small", TINY + [f"run.devices={n}"])
        res = driver.train(cfg, work / f"dev{n}", data, progress=False)
        out[f"loss_{n}"] = res["last"]["loss"]
        params[n] = driver.load_tokenizer(work / f"dev{n}").variables
    diffs = jax.tree.map(
        lambda a, b: float(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).max()),
        params[1],
        params[4],
    )
    out["max_param_diff"] = max(jax.tree.leaves(diffs))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
