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


def test_write_many_writes_what_write_bytes_writes(tmp_path):
    """Same bytes and modes as one write_bytes per file: new files 0666 less the umask, an
    existing file keeps its mode; folders are made; no temporary file stays behind."""
    arrays = [np.arange(k + 3, dtype=np.float32) for k in range(4)]
    fileio.write_bytes(tmp_path / "b" / "kept.npy", b"old")
    os.chmod(tmp_path / "b" / "kept.npy", 0o600)
    mask = os.umask(0o027)
    try:
        fileio.write_many(
            [(tmp_path / "a" / f"{k}.npy", fileio.npy_bytes(x)) for k, x in enumerate(arrays)]
            + [(tmp_path / "b" / "kept.npy", b"new")]
        )
    finally:
        os.umask(mask)
    for k, x in enumerate(arrays):
        path = tmp_path / "a" / f"{k}.npy"
        np.testing.assert_array_equal(np.load(path), x)
        assert stat.S_IMODE(path.stat().st_mode) == 0o640
    kept = tmp_path / "b" / "kept.npy"
    assert kept.read_bytes() == b"new" and stat.S_IMODE(kept.stat().st_mode) == 0o600
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == [f"{k}.npy" for k in range(4)]
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["kept.npy"]


def test_write_many_refuses_a_folder_or_a_file_as_parent_and_leaves_nothing(tmp_path):
    (tmp_path / "plain").write_text("a file")
    with pytest.raises(fileio.DataError, match="plain"):
        fileio.write_many([(tmp_path / "plain" / "x.npy", b"x")])
    (tmp_path / "d" / "x.npy").mkdir(parents=True)
    with pytest.raises(fileio.DataError, match="x.npy: is a directory"):
        fileio.write_many([(tmp_path / "d" / "y.npy", b"y"), (tmp_path / "d" / "x.npy", b"x")])
    assert sorted(p.name for p in (tmp_path / "d").iterdir()) == ["x.npy", "y.npy"]
    assert (tmp_path / "d" / "x.npy").is_dir() and (tmp_path / "d" / "y.npy").read_bytes() == b"y"


def test_file_sha256_reads_in_blocks(tmp_path):
    import hashlib

    data = bytes(range(256)) * 9000  # over one 1 MiB block
    (tmp_path / "f.bin").write_bytes(data)
    assert fileio.file_sha256(tmp_path / "f.bin") == hashlib.sha256(data).hexdigest()


def test_write_many_names_a_folder_it_may_not_write_in(tmp_path, monkeypatch):
    folder = tmp_path / "out"
    folder.mkdir()

    def denied(path, *args, **kwargs):  # what a folder this user may not write in gives
        raise PermissionError(13, "Permission denied", os.fspath(path))

    monkeypatch.setattr(fileio.os, "open", denied)
    with pytest.raises(fileio.DataError) as info:
        fileio.write_many([(folder / "f.npy", b"x")])
    assert f"{folder / 'f.npy'}: cannot write it ({folder}: permission denied)" in str(info.value)
    assert list(folder.iterdir()) == []
