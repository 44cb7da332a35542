"""Refusals and reports of the commands that read a dataset for training or synthesis: numeric
flags checked where they are parsed, skipped clips counted on screen and listed in the run
record (an error with --strict or when nothing usable is left), `data check` exit statuses,
and `synth` redoing a finished shard whose files went missing or were damaged.

Everything is refused or reported before any model trains: where a command must get past its
data, the training loop (tokenizer, trajectory) or the synthesis pipeline (synth) is stubbed,
so these tests take seconds. Real synthesis redoing a damaged shard is covered in
tests/synthesis/test_pipeline.py.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from bmocap_jax.cli.main import main
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.errors import ConfigError
from bmocap_jax.stages import synth

GOOD = ("c0", "c1", "c2")
SHORT = "short"  # 1 frame: too short for every command
GONE = "gone"  # listed in train.txt, no files

TOKENIZER_SETS = ["model.width=16", "model.code_dim=8", "model.num_codes=32", "model.depth=1",
                  "data.batch_size=4", "data.window=32", "run.log_every=1"]
TRAJECTORY_SETS = ["model.width=16", "model.depth=1", "model.heads=2", "model.mlp_dim=16",
                   "model.head_hidden=8", "data.batch_size=2", "data.min_window=16",
                   "data.max_window=32", "data.min_clip=16", "run.log_every=1"]
SYNTH_FLAGS = ["--no-trajectory", "--prior", "fallback"]


def _sets(values: list[str]) -> list[str]:
    return [a for v in values for a in ("--set", v)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Three 40-frame clips, a 1-frame clip and one listed without files (random values: no
    command here gets as far as using them)."""
    root = tmp_path_factory.mktemp("refusals_data")
    rng = np.random.default_rng(0)
    for clip_id, frames in [(c, 40) for c in GOOD] + [(SHORT, 1)]:
        layout.write_clip(
            root,
            clip_id,
            joints=rng.normal(size=(frames, 22, 3)).astype(np.float32),
            features=rng.normal(size=(frames, 263)).astype(np.float32),
        )
    layout.write_split(root, "train", [*GOOD, SHORT, GONE])
    layout.write_split(root, "clean", GOOD)
    layout.write_split(root, "too_short", [SHORT])
    layout.write_mean_std(root, np.zeros(263), np.ones(263))
    return root


def _tokenizer(data, out, *extra):
    return ["tokenizer", "train", "--data", str(data), "--workdir", str(out),
            *_sets(TOKENIZER_SETS), *extra]


def _trajectory(data, out, *extra):
    return ["trajectory", "train", "--data", str(data), "--workdir", str(out),
            *_sets(TRAJECTORY_SETS), *extra]


def _synth(data, out, *extra):
    return ["synth", str(data), str(out), *SYNTH_FLAGS, *extra]


COMMANDS = {"tokenizer": _tokenizer, "trajectory": _trajectory, "synth": _synth}


# --------------------------------------------------------------------------------------------
# Numeric flags


@pytest.mark.parametrize(
    "argv, flag, expected",
    [
        (["synth", "D", "OUT", "--no-trajectory", "--multiplier", "-1"], "--multiplier", "> 0"),
        (["synth", "D", "OUT", "--no-trajectory", "--multiplier", "0"], "--multiplier", "> 0"),
        (["synth", "D", "OUT", "--no-trajectory", "--multiplier", "nan"], "--multiplier",
         "finite number > 0"),
        (["synth", "D", "OUT", "--no-trajectory", "--shard-clips", "0"], "--shard-clips", ">= 1"),
        (["tokenizer", "train", "--data", "D", "--workdir", "OUT", "--steps", "-3"], "--steps",
         ">= 1"),
        (["trajectory", "train", "--data", "D", "--workdir", "OUT", "--steps", "0"], "--steps",
         ">= 1"),
        (["eval", "motions", "--evaluator", "E", "--data", "D", "--repeats", "0"], "--repeats",
         ">= 1"),
        (["tokenize", "--workdir", "W", "--data", "D", "--out", "OUT", "--batch-size", "0"],
         "--batch-size", ">= 1"),
    ],
)
def test_bad_numeric_flags_are_refused_when_parsed(argv, flag, expected, tmp_path, capsys):
    argv = [str(tmp_path / a) if a in ("D", "OUT", "E", "W") else a for a in argv]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}: expected" in err and expected in err
    assert not (tmp_path / "OUT").exists()


@pytest.mark.parametrize(
    "command, override, key",
    [
        ("synth", "synthesis.multiplier=-1", "synthesis.multiplier"),
        ("synth", "synthesis.multiplier=nan", "synthesis.multiplier"),
        ("synth", "shard_clips=0", "shard_clips"),
        ("tokenizer", "run.steps=-3", "run.steps"),
        ("trajectory", "run.steps=0", "run.steps"),
    ],
)
def test_bad_overrides_are_refused_before_anything_is_written(
    command, override, key, dataset, tmp_path, capsys
):
    out = tmp_path / "out"
    assert main(COMMANDS[command](dataset, out, "--set", override)) == 2
    err = capsys.readouterr().err
    value = override.split("=")[1]
    assert err.count("\n") == 1 and f"{key}" in err and "must be" in err and f"got {value}" in err
    assert not out.exists()


def test_resumed_training_refuses_fewer_steps_than_it_has(tmp_path):
    from bmocap_jax.infra import loop

    with pytest.raises(ConfigError, match="run.steps .--steps. 5 is below step 8"):
        loop.check_steps(5, 8, tmp_path)
    loop.check_steps(8, 8, tmp_path)  # already there: nothing to do, no error


# --------------------------------------------------------------------------------------------
# bmocap data check


def test_data_check_exits_1_when_it_finds_problems(dataset, capsys):
    assert main(["data", "check", str(dataset), "--split", "train"]) == 1
    captured = capsys.readouterr()
    assert f"{GONE}: missing" in captured.out and "1 problem(s) found" in captured.err
    assert main(["data", "check", str(dataset), "--split", "clean"]) == 0
    assert "3 clips loaded" in capsys.readouterr().out


# --------------------------------------------------------------------------------------------
# Skipped clips


@pytest.fixture
def no_training(monkeypatch):
    """The training loop does nothing: these tests are about the data, not the model."""
    from bmocap_jax.infra import loop

    monkeypatch.setattr(loop, "run_steps", lambda step_fn, state, *a, **k: (state, {}))


@pytest.mark.parametrize("command", ["tokenizer", "trajectory"])
def test_training_reports_skipped_clips(command, dataset, tmp_path, capsys, no_training):
    workdir = tmp_path / "work"
    assert main(COMMANDS[command](dataset, workdir, "--steps", "1")) == 0
    captured = capsys.readouterr()
    assert "skipped 2 of 5 listed clips" in captured.err
    assert f"1 missing ({GONE})" in captured.err and f"1 too short ({SHORT})" in captured.err
    assert "skipped 2 listed clips" in captured.out
    run = json.loads((workdir / "run.json").read_text())
    (report,) = run["clips"].values()
    assert report["listed"] == 5 and report["used"] == 3
    reasons = {s["id"]: s["reason"] for s in report["skipped"]}
    assert set(reasons) == {GONE, SHORT}
    assert reasons[GONE].startswith("missing:") and reasons[SHORT].startswith("too short: 1 frames")


@pytest.mark.parametrize("command", ["tokenizer", "trajectory", "synth"])
def test_strict_refuses_skipped_clips(command, dataset, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(COMMANDS[command](dataset, out, "--strict")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--strict" in err
    assert f"{GONE}: missing" in err and "cannot be used" in err
    assert not out.exists()


@pytest.mark.parametrize("command", ["tokenizer", "trajectory", "synth"])
def test_nothing_usable_left_is_an_error(command, dataset, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(COMMANDS[command](dataset, out, "--set", "split=too_short" if command == "synth"
                                  else "data.split=too_short")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "[too_short]" in err and f"too short ({SHORT})" in err
    assert not out.exists()


# --------------------------------------------------------------------------------------------
# bmocap synth: skipped source clips, and resuming over missing or damaged files


class _Stats:
    candidates = np.array([4])
    kept = np.array([3])
    total_population = np.array([6, 6])


def _fake_synthesize(key, clip_joints, params, evolution, prior, recover, clip_indices,
                     coverage=None):
    """Two motions per clip, their values set by the clip's index (as the real pipeline's
    depend only on the clip): a stand-in for `pipeline.synthesize` that compiles nothing."""
    clips = len(clip_joints)
    ramp = np.linspace(0, 1, 64 * 263, dtype=np.float32).reshape(1, 64, 263)
    features = np.repeat(np.asarray(clip_indices, np.float32), 2)[:, None, None] + ramp
    zeros = np.zeros(2 * clips, np.float32)
    return {
        "features": features,
        "new_joints": features[..., :66].reshape(-1, 64, 22, 3),
        "group": np.repeat(np.arange(clips), 2),
        "group_first_clip": np.arange(clips),
        "source_clip": np.repeat(np.arange(clips), 2),
        "start_generation": zeros.astype(np.int32),
        "end_generation": zeros.astype(np.int32),
        "start_score": zeros,
        "end_score": zeros,
        "source_poses": np.full(clips, 5),
        "population": np.full(clips, 2),
        "wanted": np.full(clips, 1),
        "stats": _Stats,
    }


def test_synth_reports_skipped_clips_and_redoes_damaged_shards(
    dataset, tmp_path, capsys, monkeypatch
):
    from bmocap_jax.synthesis import pipeline

    monkeypatch.setattr(pipeline, "synthesize", _fake_synthesize)
    out = tmp_path / "syn"
    assert main(_synth(dataset, out, "--shard-clips", "2", "--group-clips", "1")) == 0
    captured = capsys.readouterr()
    assert "skipped 2 of 5 listed clips" in captured.err and f"1 missing ({GONE})" in captured.err
    assert "skipped 2 of 5 listed source clips" in captured.out
    assert "wrote 6 motions" in captured.out
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["complete"] and {s["id"] for s in prov["clips"]["source"]["skipped"]} == {
        GONE, SHORT}
    files = sorted(p for p in out.rglob("*.np[yz]"))
    before = {p: p.read_bytes() for p in files}

    # a deleted motion (shard 0) and a truncated one (shard 1): both shards are redone
    deleted = out / layout.JOINTS_DIR / "syn_00000_0001.npy"
    truncated = out / layout.FEATURES_DIR / "syn_00001_0000.npy"
    deleted.unlink()
    truncated.write_bytes(before[truncated][:100])
    assert main(_synth(dataset, out, "--shard-clips", "2", "--group-clips", "1")) == 0
    captured = capsys.readouterr()
    assert "shard 00000 is damaged (new_joints/syn_00000_0001.npy is missing)" in captured.err
    assert "shard 00001 is damaged (new_joint_vecs/syn_00001_0000.npy has 100 bytes" in (
        captured.err
    )
    assert "redid 2 finished shard(s)" in captured.out and "wrote 6 motions" in captured.out
    assert {p: p.read_bytes() for p in files} == before

    # same size, other bytes: the recorded hash catches it
    damaged = out / layout.FEATURES_DIR / "syn_00000_0000.npy"
    damaged.write_bytes(bytes(len(before[damaged])))
    assert main(_synth(dataset, out, "--shard-clips", "2", "--group-clips", "1")) == 0
    assert "differs from its recorded sha256" in capsys.readouterr().err
    assert damaged.read_bytes() == before[damaged]

    # nothing damaged: nothing redone
    assert main(_synth(dataset, out, "--shard-clips", "2", "--group-clips", "1")) == 0
    assert "redid" not in capsys.readouterr().out


def test_synth_refuses_to_resume_over_a_changed_source(dataset, tmp_path, capsys, monkeypatch):
    from bmocap_jax.synthesis import pipeline

    monkeypatch.setattr(pipeline, "synthesize", _fake_synthesize)
    out = tmp_path / "syn"
    assert main(_synth(dataset, out, "--shard-clips", "2", "--group-clips", "1")) == 0
    manifest = synth.shard_manifest(out, 0)
    record = json.loads(manifest.read_text())
    record["sources"] = ["c9", "c1"]
    manifest.write_text(json.dumps(record))
    capsys.readouterr()
    assert main(_synth(dataset, out, "--shard-clips", "2", "--group-clips", "1")) == 2
    assert "the source changed since" in capsys.readouterr().err
