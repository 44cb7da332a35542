"""The sharded train step on 4 fake CPU devices matches 1 device, and 2 processes x 2 devices
(JAX's multi-process runtime) match 1 process x 4 devices, resume included. Each run has its own
processes (XLA_FLAGS before jax is imported); steps are blocked."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from bmocap_jax.data import toy
from bmocap_jax.infra.logging import read_jsonl
from bmocap_jax.stages import tokenizer as driver

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).parent


def _env(devices: int) -> dict:
    flags = os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}"
    return {**os.environ, "XLA_FLAGS": flags.strip(), "PYTHONPATH": str(REPO)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The toy data and the 1- and 4-device runs of multidevice_train.py."""
    root = tmp_path_factory.mktemp("multidevice")
    toy.write_toy_dataset(root / "toy", clips=14, seed=0, progress=False)
    proc = subprocess.run(
        [sys.executable, str(HERE / "multidevice_train.py"), str(root / "toy"), str(root / "runs")],
        capture_output=True, text=True, timeout=420, env=_env(4),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return root, json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.multidevice
def test_four_devices_match_one(runs):
    _, result = runs
    assert abs(result["loss_1"] - result["loss_4"]) < 1e-4 * max(1.0, abs(result["loss_1"]))
    assert result["max_param_diff"] < 1e-4  # reduction order differs across devices, not the maths


@pytest.mark.multidevice
def test_two_processes_match_one_process(runs):
    root, _ = runs
    work, port = root / "two_processes", _free_port()
    workers = [
        subprocess.Popen(
            [sys.executable, str(HERE / "distributed_train.py"), str(i), str(port),
             str(root / "toy"), str(work)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(2),
        )
        for i in range(2)
    ]
    outputs = []
    try:
        for w in workers:
            out, err = w.communicate(timeout=420)
            assert w.returncode == 0, err[-3000:]
            outputs.append(json.loads(out.strip().splitlines()[-1]))
    finally:
        for w in workers:
            w.kill()
    for i, out in enumerate(outputs):
        assert out["slot"] == [i, 2]
        assert (out["devices"], out["local_devices"]) == (4, 2)
        assert out["first_steps"] == 3 and out["resumed_from"].endswith("step 3")
    assert outputs[0]["loss"] == outputs[1]["loss"]  # one global computation, seen by both

    # process 0 alone wrote the log: one record per step, resumed without a gap or repeat
    two = read_jsonl(work / "log.jsonl")
    one = read_jsonl(root / "runs" / "dev4" / "log.jsonl")
    assert [r["step"] for r in two] == [r["step"] for r in one] == list(range(1, 7))
    for a, b in zip(one, two):
        assert abs(a["loss"] - b["loss"]) < 1e-6, (a["step"], a["loss"], b["loss"])

    # the two-process checkpoint restores in this one-device process, equal to the 4-device run
    got = driver.load_tokenizer(work).variables
    want = driver.load_tokenizer(root / "runs" / "dev4").variables
    def gap(a, b):
        return float(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).max())

    diffs = jax.tree.map(gap, got, want)
    assert max(jax.tree.leaves(diffs)) < 1e-5
