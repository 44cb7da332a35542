"""Same bits whatever the chunking, capacity or shard, in the program users run (own process,
XLA's optimisations on: `determinism_check.py`)."""

import json
import os
import subprocess
import sys
from pathlib import Path

from bmocap_jax.data import toy

REPO = Path(__file__).resolve().parents[2]


def test_bits_do_not_depend_on_chunk_capacity_or_shard(shared_data, tmp_path):
    root = tmp_path / "toy"
    toy.write_toy_dataset(root, clips=8, seed=3, holdout=(), progress=False)
    env = {**os.environ, "JAX_DISABLE_MOST_OPTIMIZATIONS": "0", "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).with_name("determinism_check.py")),
         str(shared_data), str(root)],
        capture_output=True, text=True, timeout=420, env=env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result == {k: True for k in result}, result
    assert len(result) == 10
