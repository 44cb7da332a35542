"""infra.distributed and the per-process batch rows, in this one process (the two-process run
itself is tests/tokenizer/test_multidevice.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import grain
import numpy as np
import pytest

from bmocap_jax.data import pipelines
from bmocap_jax.errors import ConfigError
from bmocap_jax.infra import distributed

REPO = Path(__file__).resolve().parents[2]


def test_process_batches_cut_the_same_global_batches():
    """Process i of n reads rows i*b..(i+1)*b-1 of every global batch: the n processes' rows,
    side by side, are the 1-process batches, and the iterator states agree."""
    elements = grain.MapDataset.range(10).repeat()
    one = iter(pipelines.process_batches(elements, 6).to_iter_dataset())
    parts = [iter(pipelines.process_batches(elements, 6, (i, 3)).to_iter_dataset())
             for i in range(3)]
    for _ in range(4):
        np.testing.assert_array_equal(next(one), np.concatenate([next(p) for p in parts]))
    assert {json.dumps(p.get_state(), sort_keys=True) for p in parts} == {
        json.dumps(one.get_state(), sort_keys=True)}
    with pytest.raises(ConfigError, match="not divisible by 4 processes"):
        pipelines.process_batches(elements, 6, (0, 4))


def test_local_rows_of_a_whole_batch(monkeypatch):
    batch = {"x": np.arange(8).reshape(4, 2), "shift": np.int32(3)}
    assert distributed.local_rows(batch) is batch  # one process: the batch itself
    monkeypatch.setattr(distributed, "process_slot", lambda: (1, 2))
    rows = distributed.local_rows(batch)
    np.testing.assert_array_equal(rows["x"], batch["x"][2:4])
    assert rows["shift"] == 3  # scalars whole
    with pytest.raises(ConfigError, match="batch_size 5 is not divisible by 2 processes"):
        distributed.local_rows({"x": np.zeros((5, 1))})


def test_cluster_detection_and_a_missing_coordinator(monkeypatch):
    for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "SLURM_JOB_ID", "SLURM_NTASKS",
                 "OMPI_COMM_WORLD_SIZE"):
        monkeypatch.delenv(name, raising=False)
    assert distributed.cluster_detected() is None
    with pytest.raises(ConfigError, match="--distributed needs a coordinator"):
        distributed.initialize()
    with pytest.raises(ConfigError, match="--process-id must be in 0..1"):
        distributed.initialize("127.0.0.1:1", num_processes=2, process_id=2)
    monkeypatch.setenv("SLURM_JOB_ID", "7")
    monkeypatch.setenv("SLURM_NTASKS", "1")
    assert distributed.cluster_detected() is None  # one task is one process
    monkeypatch.setenv("SLURM_NTASKS", "4")
    assert distributed.cluster_detected() == "Slurm"
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "h:1")
    with pytest.raises(ConfigError, match="JAX_NUM_PROCESSES must be an integer"):
        distributed.initialize()


def test_the_cli_starts_no_jax_backend_before_the_command_joins():
    """jax.distributed.initialize must come before any backend: building the parser and a
    train config may not start one (a module-level jnp constant once did)."""
    code = (
        "import jax._src.xla_bridge as xb\n"
        "from bmocap_jax.cli import main\n"
        "from bmocap_jax.cli import tokenizer\n"
        "p = main.build_parser(); main._enable_compilation_cache()\n"
        "tokenizer.resolve_config(p.parse_args(['tokenizer', 'train', '--data', 'D', "
        "'--workdir', 'W']))\n"
        "print(bool(xb._backends))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "False"
