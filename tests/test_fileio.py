"""Atomic writes: all or nothing, and files get a normal mode (not mkstemp's 0600)."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from bmocap_jax import fileio


def test_written_file_has_the_umask_mode(tmp_path):
    mask = os.umask(0o022)
    try:
        fileio.write_json(tmp_path / "a" / "x.json", {"k": np.float32(1.5)})
    finally:
        os.umask(mask)
    mode = stat.S_IMODE((tmp_path / "a" / "x.json").stat().st_mode)
    assert mode == 0o644
    assert (tmp_path / "a" / "x.json").read_text() == '{\n  "k": 1.5\n}\n'


def test_failed_write_leaves_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "x.txt"
    fileio.write_text(path, "old")
    with pytest.raises(RuntimeError):
        with fileio.atomic_path(path) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.txt"]


def test_tensors_round_trip_and_missing_file_names_itself(tmp_path):
    arrays = {"a": np.arange(6, dtype=np.float32).reshape(2, 3)}
    fileio.save_tensors(tmp_path / "t.safetensors", arrays, {"part": "test"})
    back = fileio.load_tensors(tmp_path / "t.safetensors", "a test")
    np.testing.assert_array_equal(back["a"], arrays["a"])
    with pytest.raises(Exception, match="nope.safetensors"):
        fileio.load_tensors(tmp_path / "nope.safetensors", "a test")
