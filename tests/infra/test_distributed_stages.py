"""Trajectory, generator and evaluator training on 2 processes x 2 fake devices equal 1 process
x 4 devices (about 4 minutes on 2 cores, so only with BMOCAP_LONG_TESTS=1; the tokenizer's
two-process test in tests/tokenizer/test_multidevice.py runs always)."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from bmocap_jax.infra.logging import read_jsonl

REPO = Path(__file__).resolve().parents[2]
SCRIPT = Path(__file__).with_name("distributed_stages.py")

pytestmark = [
    pytest.mark.multidevice,
    pytest.mark.skipif(os.environ.get("BMOCAP_LONG_TESTS") != "1",
                       reason="about 4 minutes: set BMOCAP_LONG_TESTS=1 to run"),
]


def _env(devices: int) -> dict:
    flags = os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}"
    return {**os.environ, "XLA_FLAGS": flags.strip(), "PYTHONPATH": str(REPO)}


def _run(args, devices):
    return subprocess.Popen([sys.executable, str(SCRIPT), *map(str, args)], env=_env(devices),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _result(proc) -> dict:
    out, err = proc.communicate(timeout=900)
    assert proc.returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1])


def test_stages_on_two_processes_match_one(tmp_path):
    _result(_run(["prepare", tmp_path], 1))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = [_run([i, port, tmp_path], 2) for i in range(2)] + [_run(["single", tmp_path], 4)]
    two0, two1, one = (_result(p) for p in procs)
    assert two0 == two1
    for name in ("traj", "gen", "eval"):
        a = read_jsonl(tmp_path / "single" / name / "log.jsonl")
        b = read_jsonl(tmp_path / "multi" / name / "log.jsonl")
        assert [r.get("step") for r in a] == [r.get("step") for r in b] and a
        for ra, rb in zip(a, b):
            if "loss" in ra:
                assert abs(ra["loss"] - rb["loss"]) <= 1e-6 * max(1.0, abs(ra["loss"])), name
    assert one["evaluator_steps"] == two0["evaluator_steps"] == 8
