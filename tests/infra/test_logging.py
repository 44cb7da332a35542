"""Direct tests of bmocap_jax.infra.logging: JSONL logs, truncation on resume, run metadata."""

from __future__ import annotations

import importlib.metadata
import json
import platform

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.infra import logging as blog


def test_jsonl_logger_appends_flushed_lines(tmp_path):
    path = tmp_path / "sub" / "log.jsonl"  # the parent folder is created
    with blog.JsonlLogger(path) as log:
        log.log({"step": 1, "loss": 0.5})
        # flushed on write: readable before the logger is closed
        assert blog.read_jsonl(path) == [{"step": 1, "loss": 0.5}]
        log.log({"step": 2, "loss": 0.25})
        assert len(path.read_text().splitlines()) == 2
    with blog.JsonlLogger(path) as log:  # a second logger appends, never truncates
        log.log({"step": 3, "loss": 0.125})
    assert [r["step"] for r in blog.read_jsonl(path)] == [1, 2, 3]
    lines = path.read_text().splitlines()
    assert all(json.loads(line) for line in lines) and path.read_text().endswith("\n")


def test_jsonl_logger_converts_arrays_to_plain_values(tmp_path):
    path = tmp_path / "log.jsonl"
    with blog.JsonlLogger(path) as log:
        log.log(
            {
                "jax_scalar": jnp.float32(1.5),
                "np_scalar": np.int64(7),
                "np_vector": np.array([1, 2, 3]),
                "jax_matrix": jnp.array([[0.5, 1.0]]),
                "one_element": np.array([4.0]),
                "text": "x",
            }
        )
    (record,) = blog.read_jsonl(path)
    assert record == {
        "jax_scalar": 1.5,
        "np_scalar": 7,
        "np_vector": [1, 2, 3],
        "jax_matrix": [[0.5, 1.0]],
        "one_element": 4.0,
        "text": "x",
    }
    assert isinstance(record["np_scalar"], int)


def test_read_jsonl_missing_file_and_blank_lines(tmp_path):
    assert blog.read_jsonl(tmp_path / "absent.jsonl") == []
    path = tmp_path / "log.jsonl"
    path.write_text('{"step": 1}\n\n  \n{"step": 2}\n')
    assert blog.read_jsonl(path) == [{"step": 1}, {"step": 2}]


def test_truncate_jsonl_drops_lines_past_step(tmp_path):
    path = tmp_path / "log.jsonl"
    with blog.JsonlLogger(path) as log:
        log.log({"note": "header without a step"})
        for step in (10, 20, 30, 40):
            log.log({"step": step, "loss": 1.0 / step})
    blog.truncate_jsonl(path, 20)
    records = blog.read_jsonl(path)
    assert records == [
        {"note": "header without a step"},
        {"step": 10, "loss": 0.1},
        {"step": 20, "loss": 0.05},
    ]
    blog.truncate_jsonl(path, 0)  # records without a step count as step 0 and stay
    assert blog.read_jsonl(path) == [{"note": "header without a step"}]
    # a logger appends after a truncation as after any other write
    with blog.JsonlLogger(path) as log:
        log.log({"step": 1})
    assert [r.get("step") for r in blog.read_jsonl(path)] == [None, 1]


def test_truncate_jsonl_missing_file_is_a_no_op(tmp_path):
    path = tmp_path / "absent.jsonl"
    blog.truncate_jsonl(path, 5)
    assert not path.exists()


def test_run_metadata_holds_config_seed_versions():
    config = {"model": {"width": 16}, "lr": 0.01}
    meta = blog.run_metadata(config, seed=42)
    assert meta["config"] == config and meta["seed"] == 42
    assert set(meta["versions"]) == set(blog.LIBRARIES)
    assert meta["versions"]["jax"] == jax.__version__
    assert meta["versions"]["numpy"] == importlib.metadata.version("numpy")
    assert meta["python"] == platform.python_version()
    assert meta["backend"] == jax.default_backend()
    assert meta["devices"] == jax.device_count()
    assert isinstance(meta["git_commit"], str) and meta["git_commit"]
    json.dumps(meta)  # must be writable as JSON


def test_library_versions_marks_absent_packages(monkeypatch):
    monkeypatch.setattr(blog, "LIBRARIES", ("jax", "surely-not-installed-pkg"))
    versions = blog.library_versions()
    assert versions == {"jax": jax.__version__, "surely-not-installed-pkg": "absent"}


def test_write_run_metadata(tmp_path):
    blog.write_run_metadata(tmp_path / "run", {"a": 1}, seed=3)
    written = json.loads((tmp_path / "run" / "run.json").read_text())
    assert written["config"] == {"a": 1} and written["seed"] == 3
    assert written["versions"]["jax"] == jax.__version__
