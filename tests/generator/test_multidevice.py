"""The sharded generator step on 4 fake CPU devices matches 1 device (own process)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.multidevice
def test_four_devices_match_one():
    env = {
        **os.environ,
        "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
        "PYTHONPATH": str(REPO),
    }
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).with_name("multidevice_step.py"))],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    for a, b in zip(result["losses_1"], result["losses_4"], strict=True):
        assert abs(a - b) < 1e-6 * max(1.0, abs(a))
    assert result["losses_1"][-1] != result["losses_1"][0]  # the steps did train
    assert result["max_param_diff"] < 1e-5
