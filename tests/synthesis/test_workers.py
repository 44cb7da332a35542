"""`bmocap synth` split across workers (`--worker I/N`, `synthesize_dataset(worker=(i, n))`):
the same bytes for any split and order, finalize only once every shard is there, bad values
refused. The stage tests run the real pipeline at the tiny SMALL settings; the CLI tests stub it
(`_fake_synthesize` of tests/cli/test_refusals.py)."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from bmocap_jax.cli.main import main
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import toy
from bmocap_jax.errors import ConfigError
from bmocap_jax.stages import synth
from tests.cli.test_refusals import _fake_synthesize
from tests.synthesis.test_pipeline import SMALL

TINY = SMALL  # the settings (and so the compiled programs) of test_pipeline.py
FINAL_FILES = ("all.txt", "train.txt", "Mean.npy", "Std.npy")


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    # 9 train clips in groups of 3: shards 0, 1, 2 (worker 0/2 takes 0 and 2)
    toy.write_toy_dataset(root, clips=11, seed=3, holdout=(), progress=False)
    return root


def folder_hashes(root) -> dict[str, str]:
    """sha256 of every file under `root`, by relative path."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*")) if p.is_file()
    }


def run_workers(source, prior, out, workers, capsys) -> list[dict]:
    summaries = []
    for worker in workers:
        summaries.append(synth.synthesize_dataset(source, out, TINY, prior, progress=False,
                                                  worker=worker))
        summaries[-1]["stderr"] = capsys.readouterr().err
    return summaries


def test_one_or_two_workers_in_any_order_write_the_same_bytes(source, prior, tmp_path, capsys):
    # every run writes to the same OUT (provenance.json records the path), then moves it away
    out = tmp_path / "out"
    run_workers(source, prior, out, [(0, 1)], capsys)
    one = out.rename(tmp_path / "one")

    (first,) = run_workers(source, prior, out, [(1, 2)], capsys)
    assert_partial(first, out, missing=[0, 2])
    assert "(00000, 00002); the split files" in first["stderr"] and first["worker"] == [1, 2]
    assert "when the last worker finishes" in first["stderr"] and "--finalize-only" in (
        first["stderr"])
    (last,) = run_workers(source, prior, out, [(0, 2)], capsys)
    assert last["complete"] and last["missing_shards"] == [] and not last["stderr"]
    backwards = out.rename(tmp_path / "backwards")

    (first,) = run_workers(source, prior, out, [(0, 2)], capsys)
    assert_partial(first, out, missing=[1])
    run_workers(source, prior, out, [(1, 2)], capsys)
    expected = folder_hashes(one)
    assert len(expected) > 20 and all(f in expected for f in FINAL_FILES)
    assert folder_hashes(backwards) == expected
    assert folder_hashes(out) == expected


def assert_partial(summary, out, missing):
    """A worker that left shards `missing` wrote no split files, Mean/Std or summary."""
    assert summary["missing_shards"] == missing and not summary["complete"]
    assert f"{len(missing)} of 3 shards not finished" in summary["stderr"]
    assert [n for n in FINAL_FILES if (out / n).exists()] == []
    assert not json.loads((out / "provenance.json").read_text())["complete"]
    assert sorted(p.stem for p in (out / synth.SHARDS_DIR).iterdir()) == [
        f"{s:05d}" for s in range(3) if s not in missing]


@pytest.mark.parametrize("worker", [(2, 2), (-1, 2), (0, 0), (1,), "0/2", (0.0, 2), None])
def test_bad_worker_values_are_refused(worker):
    with pytest.raises(ConfigError, match=r"--worker\) must be I/N"):
        synth.check_worker(worker)


def test_strided_split_and_single_process_default():
    assert synth.worker_shards(7, (1, 3)) == [1, 4]
    assert synth.worker_shards(2, (2, 3)) == []
    assert synth.default_worker() == (0, 1)


# --------------------------------------------------------------------------------------------
# Through the CLI, with the pipeline stubbed


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Five 40-frame clips of random joints: shards 0, 1, 2 at --shard-clips 2 --group-clips 1."""
    root = tmp_path_factory.mktemp("workers_data")
    rng = np.random.default_rng(0)
    ids = [f"c{k}" for k in range(5)]
    for clip_id in ids:
        layout.write_clip(root, clip_id, joints=rng.normal(size=(40, 22, 3)).astype(np.float32))
    layout.write_split(root, "train", ids)
    return root


def _synth(data, out, *extra):
    return ["synth", str(data), str(out), "--no-trajectory", "--prior", "fallback",
            "--shard-clips", "2", "--group-clips", "1", *extra]


@pytest.fixture
def stubbed(monkeypatch):
    from bmocap_jax.synthesis import pipeline

    monkeypatch.setattr(pipeline, "synthesize", _fake_synthesize)


def test_cli_workers_and_finalize_only(dataset, tmp_path, capsys, stubbed):
    out = tmp_path / "syn"
    assert main(_synth(dataset, out, "--worker", "1/2")) == 0
    captured = capsys.readouterr()
    assert "2 of 3 shards not finished (00000, 00002)" in captured.err
    assert "1/3 shards complete" in captured.out and "worker 1/2 has done its shards" in (
        captured.out)
    assert main(_synth(dataset, out, "--finalize-only")) == 1
    captured = capsys.readouterr()
    assert "(00000, 00002)" in captured.err and not (out / "Mean.npy").exists()
    assert main(_synth(dataset, out, "--worker", "0/2")) == 0
    assert "wrote 10 motions" in capsys.readouterr().out
    # finalize-only checks every shard: a damaged one is reported, kept, and blocks nothing else
    for name in ("all.txt", "Mean.npy"):
        (out / name).unlink()
    damaged = out / layout.JOINTS_DIR / "syn_00001_0000.npy"
    damaged.write_bytes(b"broken")
    assert main(_synth(dataset, out, "--finalize-only")) == 1
    err = capsys.readouterr().err
    assert "shard 00001 is damaged" in err and "re-run without --finalize-only" in err
    assert synth.shard_manifest(out, 1).is_file() and not (out / "Mean.npy").exists()
    assert main(_synth(dataset, out)) == 0  # without --worker: redoes it and finalizes
    assert "redid 1 finished shard(s)" in capsys.readouterr().out
    assert main(_synth(dataset, out, "--finalize-only")) == 0
    assert "wrote 10 motions" in capsys.readouterr().out and (out / "Mean.npy").is_file()


def test_cli_defaults_to_the_process_slot(dataset, tmp_path, capsys, stubbed, monkeypatch):
    monkeypatch.setattr(synth, "default_worker", lambda: (1, 2))
    out = tmp_path / "syn"
    assert main(_synth(dataset, out)) == 0
    assert "worker 1/2 has done its shards" in capsys.readouterr().out
    assert [p.name for p in (out / synth.SHARDS_DIR).iterdir()] == ["00001.json"]


@pytest.mark.parametrize("value", ["2/2", "3/2", "-1/2", "1", "a/b", "0/0", "1/2/3", ""])
def test_cli_refuses_bad_worker_values(value, dataset, tmp_path, capsys):
    out = tmp_path / "syn"
    assert main(_synth(dataset, out, f"--worker={value}")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--worker: expected I/N" in err and repr(value) in err
    assert not out.exists()


def test_cli_refuses_worker_with_finalize_only(dataset, tmp_path, capsys):
    assert main(_synth(dataset, tmp_path / "syn", "--worker", "0/2", "--finalize-only")) == 2
    assert "--finalize-only" in capsys.readouterr().err
