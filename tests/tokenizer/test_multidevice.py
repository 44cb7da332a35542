"""The sharded train step on 4 fake CPU devices matches 1 device (own process, blocked steps)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bmocap_jax.data import toy

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.multidevice
def test_four_devices_match_one(tmp_path):
    data = tmp_path / "toy"
    toy.write_toy_dataset(data, clips=14, seed=0, progress=False)
    env = {
        **os.environ,
        "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
        "PYTHONPATH": str(REPO),
    }
    proc = subprocess.run(
        [
            sys.executable,
            str(Path(__file__).with_name("multidevice_train.py")),
            str(data),
            str(tmp_path / "runs"),
        ],
        capture_output=True,
        text=True,
        timeout=420,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert abs(result["loss_1"] - result["loss_4"]) < 1e-4 * max(1.0, abs(result["loss_1"]))
    assert result["max_param_diff"] < 1e-4  # reduction order differs across devices, not the maths
