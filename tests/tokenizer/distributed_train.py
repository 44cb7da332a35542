"""Run as one of two processes with 2 fake CPU devices each (JAX's multi-process runtime over
127.0.0.1, CPU collectives): the tiny tokenizer run of multidevice_train.py on 4 devices.

Usage: python distributed_train.py I PORT DATA WORKDIR  (XLA_FLAGS: 2 host devices)
A worker trains to step 3, stops, then resumes to step 6 in the same process, so the resume
runs across the two processes too. Prints one JSON line with what the test checks.
"""

import json
import sys
from pathlib import Path

import jax
from multidevice_train import TINY  # the same run as the 4-device one (this file's folder)

from bmocap_jax.configs import tokenizer as tc
from bmocap_jax.infra import distributed
from bmocap_jax.stages import tokenizer as driver


def main() -> None:
    index, port = int(sys.argv[1]), int(sys.argv[2])
    data, work = Path(sys.argv[3]), Path(sys.argv[4])
    slot = distributed.initialize(f"127.0.0.1:{port}", num_processes=2, process_id=index)
    cfg = tc.get_config("cpu_small", TINY)
    first = driver.train(cfg, work, data, progress=False, max_steps=3)
    second = driver.train(cfg, work, data, progress=False)
    print(json.dumps({
        "slot": list(slot),
        "devices": jax.device_count(),
        "local_devices": jax.local_device_count(),
        "first_steps": first["steps"],
        "resumed_from": second["resumed_from"],
        "loss": second["last"]["loss"],
    }))


if __name__ == "__main__":
    main()
