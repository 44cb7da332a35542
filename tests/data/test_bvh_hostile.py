"""Hostile BVH input: headers and flags that ask for huge allocations, deep hierarchies, a
folder import that meets bad files, and a seeded fuzz of the real samples under a memory limit.

Run as a script (`python test_bvh_hostile.py SAMPLES OUT SEED COUNT`) it is the fuzz's child
process: it starts JAX, limits its own address space, then imports the mutants.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from bmocap_jax.cli.main import main
from bmocap_jax.data import bvh as B
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.errors import BmocapError, ConfigError, DataError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.stages import bvh_import

FUZZ_SAMPLES = ("131_01", "iclone_07_12")  # one per skeleton family, <= 256 frames at 20 fps
FUZZ_COUNT = 48
FUZZ_HEADROOM = 2 << 30  # address space the imports may use beyond the started process


def chain_bvh(
    joints: int = 3, frames: int = 2, frame_time: float | str = 0.05, end_sites: int = 1
) -> str:
    """A root (3 positions) and a chain of `joints` - 1 joints (one Z rotation each), the last
    with `end_sites` End Sites; nesting depth joints + 1."""
    head = [
        "HIERARCHY",
        "ROOT j0",
        "{",
        "  OFFSET 0 0 0",
        "  CHANNELS 3 Xposition Yposition Zposition",
    ]
    for i in range(1, joints):
        head += [f"JOINT j{i}", "{", "  OFFSET 0 1 0", "  CHANNELS 1 Zrotation"]
    head += ["End Site", "{", "  OFFSET 0 1 0", "}"] * end_sites + ["}"] * joints
    values = " ".join(["0.5"] * (3 + joints - 1))
    motion = ["MOTION", f"Frames: {frames}", f"Frame Time: {frame_time}"] + [values] * frames
    return "\n".join(head + motion) + "\n"


def limit_error(exc: pytest.ExceptionInfo, path: Path, name: str) -> str:
    """The message of a limit error: one line naming the file, the limit and how to raise it."""
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg, msg
    assert f"limit {name} = {getattr(B.DEFAULT_LIMITS, name)}" in msg, msg
    assert B.LIMIT_FLAGS[name] in msg and f"BvhLimits({name}=" in msg, msg
    return msg


def no_temp_files(folder: Path) -> bool:
    return not [p for p in folder.rglob("*") if p.name.endswith(".tmp")]


# ---------------------------------------------------------------------------------------------
# Header values that ask for huge arrays
# ---------------------------------------------------------------------------------------------


def test_frame_time_1000_is_refused_before_allocating(tmp_path):
    """240 frames with Frame Time 1000 asked the 20 fps resampler for 4.78 M frames (24 GB)."""
    path = tmp_path / "slow.bvh"
    path.write_text(chain_bvh(frames=240, frame_time=1000))
    tracemalloc.start()
    try:
        with pytest.raises(DataError) as err:
            B.import_bvh(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    msg = limit_error(err, path, "max_frames")
    assert "240 frames from 0.001 to 20 fps is 4780001" in msg
    assert peak < 20e6  # refused from the header: nothing frame-sized was built
    # Raising one limit leaves the others in force: the frames x nodes bound still refuses it.
    with pytest.raises(DataError) as err:
        B.import_bvh(path, limits=B.BvhLimits(max_frames=10_000_000))
    limit_error(err, path, "max_values")
    # The same bound for the library functions, and a count exactly at the limit passes.
    with pytest.raises(DataError, match="is 4780001, more than the limit max_frames = 100"):
        B.resample_times(240, 0.001, 20.0, max_frames=100, where=str(path))
    assert len(B.resample_times(7, 30.0, 20.0, max_frames=5)) == 5


def test_header_numbers_fail_cleanly(tmp_path):
    good = chain_bvh()
    cases = {
        "frames": (good.replace("Frames: 2", "Frames: " + "9" * 5000), "max_values"),
        "time_word": (good.replace("Frame Time: 0.05", "Frame Time: e"), "not a number"),
        "time_inf": (good.replace("Frame Time: 0.05", "Frame Time: 1e999"), "finite positive"),
        "time_tiny": (good.replace("Frame Time: 0.05", "Frame Time: 1e-320"), "finite positive"),
        "time_neg": (good.replace("Frame Time: 0.05", "Frame Time: -20"), "finite positive"),
        "channels": (good.replace("CHANNELS 1 ", "CHANNELS 1000000000 ", 1), "channel count"),
        "channels_nan": (good.replace("CHANNELS 1 ", "CHANNELS nan ", 1), "non-finite"),
        "offset_nan": (good.replace("OFFSET 0 1 0", "OFFSET 0 nan 0", 1), "non-finite OFFSET"),
        "offset_huge": (good.replace("OFFSET 0 1 0", "OFFSET 0 1e12 0", 1), "beyond"),
        "value_huge": (good.replace("0.5", "-1e300", 1), "huge value -1e.300 .* j0 Xposition"),
        "padded": (good + "1 " * 100_000, "far more than 2 frames x 5 channels need"),
    }
    for name, (text, words) in cases.items():
        path = tmp_path / f"{name}.bvh"
        path.write_text(text)
        with pytest.raises(DataError, match=words) as err:
            B.read_bvh(path)
        assert str(path) in str(err.value) and "\n" not in str(err.value), name


def test_deep_and_wide_hierarchies(tmp_path):
    """1500 nested joints made the recursive parser raise RecursionError; it is iterative now,
    bounded by max_depth (checked while parsing), and format_bvh writes it back."""
    assert sys.getrecursionlimit() < 1500
    deep = tmp_path / "deep.bvh"
    deep.write_text(chain_bvh(joints=1500))
    with pytest.raises(DataError) as err:
        B.read_bvh(deep)
    msg = limit_error(err, deep, "max_depth")
    assert "line " in msg and "hierarchy depth is 101" in msg
    roomy = B.BvhLimits(max_depth=2000, max_joints=2000)
    parsed = B.read_bvh(deep, limits=roomy)
    assert len(parsed.joints) == 1501 and B.hierarchy_depth(parsed.parents) == 1501
    again = B.parse_bvh(B.format_bvh(parsed), limits=roomy)
    assert again.parents == parsed.parents and again.names == parsed.names
    np.testing.assert_array_equal(again.motion, parsed.motion)
    wide = tmp_path / "wide.bvh"
    wide.write_text(chain_bvh(joints=1, end_sites=1000))  # root + 1000 End Sites
    with pytest.raises(DataError) as err:
        B.read_bvh(wide)
    assert "number of hierarchy nodes is 1001" in limit_error(err, wide, "max_joints")
    # A parsed Bvh handed to the importer is checked against the limits too.
    with pytest.raises(DataError, match="hierarchy depth is 1501, more than the limit max_depth"):
        B.import_bvh(parsed, limits=B.BvhLimits(max_joints=2000))


def test_limits_are_validated():
    for bad in (0, -1, 2.5, True, None):
        with pytest.raises(ConfigError, match="max_frames must be a positive integer"):
            B.BvhLimits(max_frames=bad)
    assert B.limits_with(max_frames=None, max_depth=7) == B.BvhLimits(max_depth=7)


# ---------------------------------------------------------------------------------------------
# Numeric flags and arguments
# ---------------------------------------------------------------------------------------------

BAD_NUMBERS = ("0", "-20", "nan", "inf", "x")


def _exits_2(argv: list[str], capsys, words: str) -> None:
    with pytest.raises(SystemExit) as ex:
        main(argv)
    assert ex.value.code == 2
    assert words in capsys.readouterr().err


def test_bad_numeric_flags_exit_2_and_write_nothing(tmp_path, capsys):
    joints = tmp_path / "j.npy"
    np.save(joints, np.zeros((4, 22, 3), np.float32))
    good = tmp_path / "good.bvh"
    good.write_text(chain_bvh())
    out = tmp_path / "out"
    export = ["export-bvh", str(joints), str(out / "x.bvh")]
    imp = ["import-bvh", str(good), "--out", str(out)]
    rend = ["render", str(joints), "--out", str(out / "x.gif")]
    for value in BAD_NUMBERS:
        _exits_2([*export, "--fps", value], capsys, "argument --fps: expected a finite number > 0")
    _exits_2([*imp, "--fps", "-20"], capsys, "argument --fps")
    _exits_2([*rend, "--fps", "0"], capsys, "argument --fps")
    for flag in ("--dpi", "--stride", "--max-pixels"):
        _exits_2([*rend, flag, "0"], capsys, f"argument {flag}: expected a whole number >= 1")
    for flag in B.LIMIT_FLAGS.values():
        _exits_2([*imp, flag, "0"], capsys, f"argument {flag}")
    _exits_2([*rend, "--max-frames", "-1"], capsys, "argument --max-frames")
    assert not out.exists()
    # The same checks in the Python API, as ConfigError.
    for value in (0.0, -20.0, math.nan, math.inf):
        with pytest.raises(ConfigError, match="fps must be a finite positive number"):
            B.export_bvh(np.zeros((4, 22, 3)), fps=value)
        with pytest.raises(ConfigError, match="fps"):
            B.import_bvh(good, fps=value)
        with pytest.raises(ConfigError, match="fps"):
            bvh_import.import_bvh_files([good], out, fps=value, progress=False)
    from bmocap_jax.stages import render  # here: the fuzz's child process need not load matplotlib

    with pytest.raises(ConfigError, match="dpi must be a whole number"):
        render.render_files([joints], out / "x.gif", dpi=0)
    assert not out.exists()


def test_tiny_frame_times_survive_format_bvh():
    """export-bvh at 1e5 fps wrote 'Frame Time: 0.00000000', which import-bvh refused."""
    bvh = B.parse_bvh(chain_bvh())
    bvh.frame_time = 1e-5
    assert B.parse_bvh(B.format_bvh(bvh)).fps == pytest.approx(1e5)


def test_huge_fps_and_long_files_fail_cleanly_from_the_cli(tmp_path, capsys):
    good, slow = tmp_path / "good.bvh", tmp_path / "slow.bvh"
    good.write_text(chain_bvh())
    slow.write_text(chain_bvh(frames=240, frame_time=1000))
    out = tmp_path / "ds"
    assert main(["import-bvh", str(good), "--out", str(out), "--fps", "10000000"]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress bar
    assert last.startswith("bmocap import-bvh: error: no clip imported (1 failed)")
    assert str(good) in last and "limit max_frames = 100000" in last
    report = json.loads((out / "report.json").read_text())  # the failure is on record
    assert "max_frames" in report["failed"][str(good)]
    assert not (out / "all.txt").exists() and not (out / layout.JOINTS_DIR).exists()
    # `bmocap render` of the same file: refused from the header, no GIF, nothing half-written.
    gif = tmp_path / "slow.gif"
    assert main(["render", str(slow), "--out", str(gif)]) == 2
    err = capsys.readouterr().err
    assert str(slow) in err and "max_frames" in err and "--max-frames" in err
    # --max-frames is passed through: raised, the next bound (frames x nodes) speaks.
    assert main(["render", str(slow), "--out", str(gif), "--max-frames", "9000000"]) == 2
    assert "max_values" in capsys.readouterr().err
    # The animation itself is bounded too (the GIF writer holds every frame).
    joints = tmp_path / "j.npy"
    np.save(joints, np.zeros((4, 22, 3), np.float32))
    assert main(["render", str(joints), "--out", str(gif), "--max-pixels", "1000"]) == 2
    assert "more than the limit max_pixels = 1000" in capsys.readouterr().err
    assert not gif.exists() and no_temp_files(tmp_path)


# ---------------------------------------------------------------------------------------------
# A folder import meeting bad files (a stand-in importer keeps these tests free of jit)
# ---------------------------------------------------------------------------------------------


def _fake_import(behaviour: dict[str, BaseException]):
    """An import_bvh that raises `behaviour[stem]` or returns a tiny valid clip."""

    def fake(path, **kwargs):
        stem = Path(path).stem
        if stem in behaviour:
            raise behaviour[stem]
        joints = np.zeros((5, 22, 3), np.float32)
        joints[..., 1] = np.arange(22)[None] * 0.05
        report = {
            "file": str(path),
            "skeleton": "test",
            "source_frames": 5,
            "fps_used": 20.0,
            "duration_s": 0.2,
            "frames": 5,
            "units": "m",
            "up_axis": "+y",
            "leg_length_m": 0.8,
            "bone_length_error_m": 0.0,
            "warnings": [],
            "mapping": {},
        }
        feats = np.zeros((4, codec.FEATURE_DIM), np.float32)
        return B.BvhImport(kwargs["name"], joints, feats, joints[:4], report)

    return fake


def _folder(tmp_path: Path, stems: list[str]) -> Path:
    src = tmp_path / "in"
    src.mkdir()
    for stem in stems:
        (src / f"{stem}.bvh").write_text("stand-in")
    return src


def test_one_bad_file_never_stops_the_others(tmp_path, monkeypatch, capsys):
    behaviour = {
        "b_recursion": RecursionError("maximum recursion depth exceeded"),
        "c_memory": MemoryError(),
        "d_data": DataError("d_data.bvh: truncated"),
    }
    monkeypatch.setattr(B, "import_bvh", _fake_import(behaviour))
    src = _folder(tmp_path, ["a_good", "b_recursion", "c_memory", "d_data", "e_good"])
    out = tmp_path / "ds"
    assert main(["import-bvh", str(src), "--out", str(out)]) == 1
    assert layout.read_split(out, "all") == ["a_good", "e_good"]
    failed = json.loads((out / "report.json").read_text())["failed"]
    assert set(failed) == {str(src / f"{s}.bvh") for s in behaviour}
    assert "unexpected RecursionError" in failed[str(src / "b_recursion.bvh")]
    assert "unexpected MemoryError" in failed[str(src / "c_memory.bvh")]
    md = (out / "report.md").read_text()
    assert all(f"{s}.bvh" in md for s in behaviour) and no_temp_files(out)


def test_an_interrupted_import_keeps_the_clips_done(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(B, "import_bvh", _fake_import({"b_stop": KeyboardInterrupt()}))
    src = _folder(tmp_path, ["a_good", "b_stop", "c_never"])
    out = tmp_path / "ds"
    assert main(["import-bvh", str(src), "--out", str(out)]) == 130
    assert layout.read_split(out, "all") == ["a_good"]
    report = json.loads((out / "report.json").read_text())
    assert list(report["clips"]) == ["a_good"]
    assert report["last_run"]["stopped"] == "stopped after 1 of 3 files by KeyboardInterrupt"
    assert "did not finish" in (out / "report.md").read_text()
    assert not (out / layout.JOINTS_DIR / "c_never.npy").exists()


def test_when_every_file_fails_the_report_says_why(tmp_path, monkeypatch):
    behaviour = {"a": DataError("a.bvh: bad"), "b": ValueError("odd")}
    monkeypatch.setattr(B, "import_bvh", _fake_import(behaviour))
    src = _folder(tmp_path, ["a", "b"])
    out = tmp_path / "ds"
    with pytest.raises(DataError, match=r"no clip imported \(2 failed\).*report.md"):
        bvh_import.import_bvh_files([src], out, progress=False)
    failed = json.loads((out / "report.json").read_text())["failed"]
    assert failed[str(src / "a.bvh")] == "a.bvh: bad" and "ValueError" in failed[str(src / "b.bvh")]
    assert not (out / "all.txt").exists()


# ---------------------------------------------------------------------------------------------
# Fuzz: seeded mutations of the real samples, in a child process with a bounded address space
# ---------------------------------------------------------------------------------------------

HUGE = ("1e308", "-1e308", "nan", "-inf", "1e30", "1e8", "-1e6", "-5", "0", "9" * 20, "1e-320")
NUMBER = re.compile(rb"(?<!\S)[-+]?\d+(\.\d*)?([eE][-+]?\d+)?(?!\S)")  # a whole token
KINDS = ("truncate", "flip", "number", "header_number", "duplicate", "header_duplicate")


def _header_end(data: bytes) -> int:
    """Offset just after the 'Frame Time' line (the hierarchy and the MOTION header)."""
    at = data.find(b"Frame Time")
    return data.find(b"\n", at) + 1 if at >= 0 else len(data)


def mutate(rng: np.random.Generator, data: bytes, kind: str) -> bytes:
    """One seeded mutation of a BVH file's bytes."""
    head = _header_end(data)
    if kind == "truncate":
        cut = int(rng.integers(0, head)) if rng.random() < 0.4 else int(rng.integers(0, len(data)))
        return data[:cut]
    if kind == "flip":
        out = bytearray(data)
        for _ in range(int(rng.integers(1, 6))):
            i = int(rng.integers(0, head)) if rng.random() < 0.5 else int(rng.integers(0, len(out)))
            out[i] = int(rng.integers(0, 256))
        return bytes(out)
    if kind in ("number", "header_number"):
        out = data
        for _ in range(int(rng.integers(1, 3))):
            lo, hi = (0, _header_end(out)) if kind == "header_number" else (0, len(out))
            start = int(rng.integers(lo, hi))
            m = NUMBER.search(out, start)
            if m is None:
                continue
            out = out[: m.start()] + HUGE[int(rng.integers(len(HUGE)))].encode() + out[m.end() :]
        return out
    lines = data.split(b"\n")
    n_head = data[:head].count(b"\n")
    for _ in range(int(rng.integers(1, 4))):
        i = int(rng.integers(0, n_head if kind == "header_duplicate" else len(lines)))
        lines.insert(i, lines[i])
    return b"\n".join(lines)


def check_valid(result: B.BvhImport) -> None:
    t = result.joints.shape[0]
    assert t >= 2 and result.joints.shape == (t, 22, 3)
    assert result.features.shape == (t - 1, codec.FEATURE_DIM)
    assert result.new_joints.shape == (t - 1, 22, 3)
    for a in (result.joints, result.features, result.new_joints):
        assert a.dtype == np.float32 and np.isfinite(a).all()


def _address_space() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmSize")


def slow_sample(data: bytes, frames: int = 240) -> bytes:
    """The reported case from a real file: its first `frames` frames, 'Frame Time: 1000'."""
    head, motion = data.split(b"MOTION", 1)
    rows = motion.strip().split(b"\n")[2 : 2 + frames]
    return head + b"MOTION\nFrames: %d\nFrame Time: 1000\n" % frames + b"\n".join(rows) + b"\n"


def fuzz_child(samples: Path, out: Path, seed: int, count: int) -> dict:
    """Start JAX, limit the address space to what it holds + FUZZ_HEADROOM, then import the
    reported case and `count` mutants (the valid ones compile under the limit too)."""
    import resource

    import jax.numpy as jnp

    jnp.zeros(1).block_until_ready()
    limit = _address_space() + FUZZ_HEADROOM
    resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))
    crashes: list[str] = []
    try:  # the limit is in force: twice the headroom cannot be had (once may just fit, when
        # the process unmapped something after VmSize was read)
        np.empty(2 * FUZZ_HEADROOM, np.uint8)
        crashes.append("the address-space limit is not in force")
    except MemoryError:
        pass
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    originals = [(samples / f"{name}.bvh").read_bytes() for name in FUZZ_SAMPLES]
    cases = [("reported_frame_time_1000", slow_sample(originals[0]))]
    for i in range(count):
        kind = KINDS[i % len(KINDS)]
        cases.append((f"m{i:03d}_{kind}", mutate(rng, originals[int(rng.integers(2))], kind)))
    outcomes: dict[str, int] = {}
    for name, data in cases:
        path = out / f"{name}.bvh"
        path.write_bytes(data)
        try:
            check_valid(B.import_bvh(path))
            outcome = "valid"
        except BmocapError as exc:
            outcome = type(exc).__name__
            if str(path) not in str(exc) or "\n" in str(exc):
                crashes.append(f"{path.name}: message without the file or on several lines: {exc}")
            if name.startswith("reported") and "max_frames" not in str(exc):
                crashes.append(f"{path.name}: {exc}")
        except BaseException as exc:  # MemoryError (the limit), AssertionError, anything else
            outcome = "crash"
            crashes.append(f"{path.name}: {type(exc).__name__}: {str(exc)[:300]}")
        outcomes[outcome] = outcomes.get(outcome, 0) + 1
    seconds = round(time.perf_counter() - t0, 2)
    return {"outcomes": outcomes, "crashes": crashes, "limit": limit, "seconds": seconds}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_AS and /proc: Linux")
def test_fuzzed_samples_fail_cleanly_under_a_memory_limit(bvh_samples, tmp_path):
    """Mutants of the real samples (and the reported Frame Time 1000 case) under an address
    space of the started process + 2 GB: each gives a clean one-line BmocapError naming the
    file, or a finite clip of the expected shapes; never MemoryError or another exception."""
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, __file__, str(bvh_samples), str(tmp_path), "20240611", str(FUZZ_COUNT)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["crashes"] == [], result
    outcomes = result["outcomes"]
    assert sum(outcomes.values()) == FUZZ_COUNT + 1
    assert outcomes.get("valid", 0) >= 3 and outcomes.get("DataError", 0) >= FUZZ_COUNT // 2, (
        outcomes
    )
    took = time.perf_counter() - t0
    print(f"fuzz: {outcomes}; imports {result['seconds']} s, with the process {took:.1f} s")


if __name__ == "__main__":
    samples_dir, out_dir, seed_text, count_text = sys.argv[1:5]
    summary = fuzz_child(Path(samples_dir), Path(out_dir), int(seed_text), int(count_text))
    print(json.dumps(summary))
