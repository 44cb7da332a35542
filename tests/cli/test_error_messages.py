"""User errors end in one line, `bmocap CMD: error: ...` naming the file or key, with exit status 2
and no traceback (`--debug` / BMOCAP_DEBUG=1 add it): damaged checkpoints, damaged evaluator
folders, output paths that are folders or cannot be written, folders given for files, workdirs
of the wrong kind, and config values out of range. Everything is hand-made and tiny: nothing
trains.
"""

from __future__ import annotations

import json
import os
import shutil
import stat

import numpy as np
import pytest

from bmocap_jax import fileio
from bmocap_jax.cli.main import main
from bmocap_jax.configs import base as config_base
from bmocap_jax.configs import evaluator as ec
from bmocap_jax.configs import generator as gc
from bmocap_jax.configs import tokenizer as tc
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.errors import DataError
from bmocap_jax.infra.checkpointing import Checkpointer, abstract_like

TINY = ["model.width=16", "model.code_dim=8", "model.num_codes=32", "model.depth=1",
        "data.batch_size=4", "data.window=32", "run.log_every=1"]
STEP = 2


def one_line_error(capsys, command: str) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and "Event loop is closed" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"bmocap {command}: error: "), lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def tokenizer_workdir(tmp_path_factory):
    """A tokenizer workdir as `bmocap tokenizer train` leaves it (run.json, checkpoints/2/) with
    the real state layout (all zeros: it never trained)."""
    import jax

    from bmocap_jax.infra import sharding
    from bmocap_jax.stages import tokenizer as driver

    workdir = tmp_path_factory.mktemp("tok")
    cfg = tc.get_config("cpu_small", TINY)
    tree = driver._abstract_tree(cfg, sharding.make_mesh(1))  # the tree load_tokenizer restores
    zeros = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), tree)
    with Checkpointer(workdir / "checkpoints") as ckpt:
        ckpt.save(STEP, zeros, {}, config_base.to_dict(cfg))
    fileio.write_json(workdir / "run.json", {"config": {"tokenizer": config_base.to_dict(cfg)}})
    return workdir


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    rng = np.random.default_rng(0)
    for clip_id in ("a", "b", "c"):
        layout.write_clip(root, clip_id, joints=rng.normal(size=(80, 22, 3)).astype(np.float32),
                          features=rng.normal(size=(80, 263)).astype(np.float32))
    layout.write_split(root, "train", ["a", "b", "c"])
    layout.write_mean_std(root, np.zeros(263), np.ones(263))
    return root


def damage(workdir, dst, how: str):
    """A copy of `workdir` whose checkpoint files are replaced by garbage, cut in half, or
    (arrays) whose array data files alone are overwritten."""
    shutil.copytree(workdir, dst)
    for path in sorted((dst / "checkpoints" / str(STEP)).rglob("*")):
        if not path.is_file():
            continue
        data = path.read_bytes()
        if how == "garbage":
            path.write_bytes(b"\x00\xffgarbage" * 4)
        elif how == "truncated":
            path.write_bytes(data[: len(data) // 2])
        elif how == "arrays" and f"{os.sep}d{os.sep}" in str(path):
            path.write_bytes(b"\x00" * 10)
    return dst


@pytest.mark.parametrize("how", ["garbage", "truncated", "arrays"])
def test_a_damaged_checkpoint_is_one_line(tokenizer_workdir, tmp_path, capsys, how):
    work = damage(tokenizer_workdir, tmp_path / "w", how)
    assert main(["tokenizer", "eval", "--workdir", str(work), "--data", str(tmp_path)]) == 2
    line = one_line_error(capsys, "tokenizer eval")
    assert f"{work / 'checkpoints' / str(STEP)}: checkpoint of step {STEP} is damaged" in line
    if how == "arrays":
        assert "array files in state/ cannot be read" in line
    else:
        assert "damaged files: _CHECKPOINT_METADATA" in line


def test_damaged_checkpoints_for_tokenize_generate_and_resume(
    tokenizer_workdir, dataset, tmp_path, capsys
):
    work = damage(tokenizer_workdir, tmp_path / "w", "truncated")
    out = tmp_path / "tokens"
    argv = ["tokenize", "--workdir", str(work), "--data", str(dataset), "--out", str(out)]
    assert main(argv) == 2
    assert "is damaged" in one_line_error(capsys, "tokenize") and not out.exists()
    argv = ["tokenizer", "train", "--data", str(dataset), "--workdir", str(work), "--resume",
            *[a for s in TINY for a in ("--set", s)]]
    assert main(argv) == 2
    assert f"checkpoints/{STEP}: checkpoint of step {STEP} is damaged" in one_line_error(
        capsys, "tokenizer train")
    # a generator workdir (no run.json: its kind comes from the damaged checkpoint itself)
    gen = tmp_path / "gen"
    with Checkpointer(gen / "checkpoints") as ckpt:
        ckpt.save(STEP, {"x": np.zeros(3, np.float32)}, {},
                  {"generator": config_base.to_dict(gc.CPU_SMALL), "tokenizer_hash": "h"})
    shutil.rmtree(tmp_path / "g2", ignore_errors=True)
    gen = damage(gen, tmp_path / "g2", "garbage")
    out = tmp_path / "samples"
    argv = ["generate", "--workdir", str(gen), "--tokenizer", str(work), "--text", "a person walks",
            "--out", str(out)]
    assert main(argv) == 2
    assert f"{gen / 'checkpoints' / str(STEP)}: checkpoint" in one_line_error(capsys, "generate")
    assert not out.exists()


def test_debug_shows_the_traceback(tokenizer_workdir, tmp_path, capsys, monkeypatch):
    work = damage(tokenizer_workdir, tmp_path / "w", "garbage")
    argv = ["tokenizer", "eval", "--workdir", str(work), "--data", str(tmp_path)]
    assert main(["--debug", *argv]) == 2
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "UnicodeDecodeError" in err
    assert err.strip().splitlines()[-1].startswith("bmocap tokenizer eval: error: ")
    monkeypatch.setenv("BMOCAP_DEBUG", "1")
    assert main(argv) == 2
    assert "Traceback" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (b'{"format": "bmocap-text-motion-evaluator", "vers', "not valid JSON"),
        (b"\xff\xfe\x00garbage", "not UTF-8"),
        (b"[1, 2]", "holds a list, expected a JSON object"),
    ],
    ids=["truncated", "binary", "list"],
)
def test_a_damaged_evaluator_json_names_it(tmp_path, capsys, content, expected):
    folder = tmp_path / "evaluator"
    folder.mkdir()
    (folder / "evaluator.json").write_bytes(content)
    assert main(["eval", "motions", "--evaluator", str(folder), "--data", str(tmp_path)]) == 2
    line = one_line_error(capsys, "eval motions")
    assert f"{folder / 'evaluator.json'}: " in line and expected in line


def test_output_paths_that_cannot_be_written(tmp_path, capsys, monkeypatch):
    from bmocap_jax.cli import features

    # the encoding itself is not under test: skip its compile
    monkeypatch.setattr(features.codec, "encode",
                        lambda joints, mode: np.zeros((len(joints) - 1, 263), np.float32))
    joints = tmp_path / "j.npy"
    np.save(joints, np.random.default_rng(0).normal(size=(8, 22, 3)).astype(np.float32))
    folder = tmp_path / "out"
    folder.mkdir()
    assert main(["features", "encode", str(joints), str(folder)]) == 2
    line = one_line_error(capsys, "features encode")
    assert f"{folder}: is a directory, expected a file path to write" in line
    (tmp_path / "plain").write_text("x")
    assert main(["features", "encode", str(joints), str(tmp_path / "plain" / "f.npy")]) == 2
    assert f"{tmp_path / 'plain'} is a file, not a directory" in one_line_error(
        capsys, "features encode")

    def denied(*args, dir=None, **kwargs):  # a folder this user may not write in
        raise PermissionError(13, "Permission denied", os.path.join(dir, ".f.npy.x.tmp"))

    monkeypatch.setattr(fileio.tempfile, "mkstemp", denied)
    assert main(["features", "encode", str(joints), str(folder / "f.npy")]) == 2
    line = one_line_error(capsys, "features encode")
    assert f"{folder / 'f.npy'}: cannot write it ({folder}: permission denied)" in line
    assert list(folder.iterdir()) == []


def test_os_and_json_errors_at_the_cli_boundary_but_not_bugs(tmp_path, capsys, monkeypatch):
    """Errors that escape a command without a DataError still end in one line; a bug does not
    (its traceback shows)."""
    from bmocap_jax.stages import tokenizer as driver

    argv = ["tokenizer", "eval", "--workdir", str(tmp_path), "--data", str(tmp_path)]

    def raises(exc):
        def load(*args, **kwargs):
            raise exc
        return load

    monkeypatch.setattr(driver, "load_tokenizer", raises(PermissionError(13, "x", "/w/f.json")))
    assert main(argv) == 2
    assert one_line_error(capsys, "tokenizer eval").endswith("/w/f.json: permission denied")
    monkeypatch.setattr(driver, "load_tokenizer", raises(json.JSONDecodeError("Expecting", "{", 1)))
    assert main(argv) == 2
    assert "a JSON file is damaged" in one_line_error(capsys, "tokenizer eval")
    monkeypatch.setattr(driver, "load_tokenizer", raises(TypeError("a bug")))
    with pytest.raises(TypeError, match="a bug"):
        main(argv)


def test_a_folder_given_for_a_file(tmp_path, capsys):
    assert main(["features", "encode", str(tmp_path), str(tmp_path / "f.npy")]) == 2
    assert f"{tmp_path}: is a directory, expected a file" in one_line_error(
        capsys, "features encode")
    with pytest.raises(DataError, match="is a directory, expected a file"):
        fileio.load_tensors(tmp_path, "a test")
    with pytest.raises(DataError, match="file not found"):
        layout.load_npy(tmp_path / "missing.npy")


def test_a_workdir_of_the_wrong_kind_says_what_it_is(tokenizer_workdir, tmp_path, capsys):
    evaluator_run = tmp_path / "evaluator_run"
    evaluator_run.mkdir()
    fileio.write_json(evaluator_run / "run.json", {"config": config_base.to_dict(ec.CPU_SMALL)})
    evaluator_folder = tmp_path / "evaluator_folder"
    evaluator_folder.mkdir()
    fileio.write_json(evaluator_folder / "evaluator.json", {"format": "x"})
    for folder, what in [(evaluator_run, "an evaluator workdir"),
                         (evaluator_folder, "an evaluator folder (evaluator.json)")]:
        assert main(["tokenizer", "eval", "--workdir", str(folder), "--data", str(tmp_path)]) == 2
        assert (f"{folder}: this is {what}, expected a tokenizer workdir (made by 'bmocap "
                "tokenizer train')") in one_line_error(capsys, "tokenizer eval")
    out = tmp_path / "rec.npy"
    argv = ["trajectory", "recover", "--workdir", str(tokenizer_workdir), str(out), str(out)]
    assert main(argv) == 2
    assert "this is a tokenizer workdir, expected a trajectory workdir" in one_line_error(
        capsys, "trajectory recover")
    argv = ["eval", "motions", "--evaluator", str(tokenizer_workdir), "--data", str(tmp_path)]
    assert main(argv) == 2
    assert "this is a tokenizer workdir, not an evaluator folder" in one_line_error(
        capsys, "eval motions")


def test_bad_config_values_refused_before_any_folder_is_made(dataset, tmp_path, capsys):
    out = tmp_path / "synthetic"
    argv = ["synth", str(dataset), str(out), "--no-trajectory", "--prior", "fallback",
            "--set", "synthesis.frames=1"]
    assert main(argv) == 2
    line = one_line_error(capsys, "synth")
    assert "--set synthesis.frames=1: synthesis.frames must be an integer >= 2, got 1" in line
    assert not out.exists()
    work = tmp_path / "work"
    argv = ["tokenizer", "train", "--data", str(dataset), "--workdir", str(work),
            "--set", "model.width=-8"]
    assert main(argv) == 2
    line = one_line_error(capsys, "tokenizer train")
    assert "--set model.width=-8: model.width must be an integer >= 1, got -8" in line
    assert not work.exists()


# --------------------------------------------------------------------------------------------
# The readers and writers under the CLI


@pytest.mark.parametrize("mask", [0o022, 0o027, 0o077, 0o002])
def test_atomic_writes_respect_the_umask(tmp_path, mask):
    old = os.umask(mask)
    try:
        assert fileio.current_umask() == mask
        fileio.write_json(tmp_path / "a.json", {"k": 1})
        fileio.save_npy(tmp_path / "a.npy", np.zeros(3))
        fileio.save_tensors(tmp_path / "a.safetensors", {"x": np.zeros(2)}, {})
        with fileio.atomic_path(tmp_path / "a.bin") as tmp:
            tmp.write_bytes(b"x")
        assert os.umask(mask) == mask  # reading it left it as it was
    finally:
        os.umask(old)
    for name in ("a.json", "a.npy", "a.safetensors", "a.bin"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o666 & ~mask, name


def test_a_rewritten_file_keeps_its_mode(tmp_path):
    path = tmp_path / "secret.json"
    fileio.write_json(path, {"v": 1})
    path.chmod(0o600)
    fileio.write_json(path, {"v": 2})
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and json.loads(path.read_text()) == {"v": 2}


def test_read_json_names_the_file(tmp_path):
    with pytest.raises(DataError, match="is a directory, expected a file"):
        fileio.read_json(tmp_path)
    with pytest.raises(DataError, match="missing.json: file not found"):
        fileio.read_json(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text('{"a": ')
    with pytest.raises(DataError, match="bad.json: not valid JSON"):
        fileio.read_json(tmp_path / "bad.json")
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe")
    with pytest.raises(DataError, match="bin.json: not a JSON file"):
        fileio.read_json(tmp_path / "bin.json")


def test_checkpointer_reports_damaged_arrays_and_items(tmp_path):
    state = {"w": np.arange(60_000, dtype=np.float32).reshape(200, 300)}  # too big to inline
    with Checkpointer(tmp_path / "c") as ckpt:
        ckpt.save(1, state, {}, {"model": {}})
        ckpt.save(3, state, {}, {"model": {}})
    for path in (tmp_path / "c" / "3" / "state").rglob("*"):
        if path.is_file() and f"{os.sep}d{os.sep}" in str(path):
            path.write_bytes(b"\x00" * 10)
    with Checkpointer(tmp_path / "c") as ckpt:
        with pytest.raises(DataError, match=r"c/3: checkpoint of step 3 is damaged.*array files "
                                            r"in state/ cannot be read.*delete .*c/3 to fall "
                                            r"back to step 1"):
            ckpt.restore(abstract_like(state))
        assert ckpt.read_config(3) == {"model": {}}
        np.testing.assert_array_equal(ckpt.restore(abstract_like(state), 1)[0]["w"], state["w"])
        with pytest.raises(DataError, match="another model's state"):
            ckpt.restore(abstract_like({"other": state["w"]}), 1)
        with pytest.raises(DataError, match=r"no checkpoint of step 2 \(steps: 1, 3\)"):
            ckpt.read_config(2)
    (tmp_path / "c" / "1" / "config" / "metadata").write_text("[1, 2]")
    with Checkpointer(tmp_path / "c") as ckpt:
        with pytest.raises(DataError, match=r"config/metadata holds a list, expected a JSON"):
            ckpt.read_config(1)


def test_damaged_json_beside_models_names_the_file(tmp_path, capsys):
    """A damaged t2mgpt.json (converted T2M-GPT folder) is a one-line error naming it."""
    from bmocap_jax.cli.main import main
    from bmocap_jax.interop import t2mgpt

    folder = tmp_path / "t2mgpt"
    folder.mkdir()
    (folder / t2mgpt.MANIFEST).write_text("{not json")
    argv = ["generate", "--workdir", str(folder), "--tokenizer", str(folder), "--text", "a",
            "--out", str(tmp_path / "out")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{folder / t2mgpt.MANIFEST}: not valid JSON" in err[0]
