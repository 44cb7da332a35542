"""Hostile HumanML3D arrays: seeded mutations of the real samples' feature and joint files go
through `bmocap features encode|decode` under an address-space limit. Each must end in a clean
one-line error naming the file (exit 2) or a finite output of the expected shape (exit 0)."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bmocap_jax.data import humanml3d as layout

HEADROOM = 2 * 1024**3
COUNT = 40
KINDS = ("truncate", "flip", "forge_rows", "shape", "dtype", "values", "huge", "pickle")


def _save(path: Path, arr: np.ndarray, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=allow_pickle)
    path.write_bytes(buf.getvalue())
    return buf.getvalue()


def mutate(rng: np.random.Generator, arr: np.ndarray, path: Path, kind: str) -> None:
    """Write one seeded mutation of `arr` to `path`."""
    if kind in ("truncate", "flip", "forge_rows"):
        data = bytearray(_save(path, arr))
        if kind == "truncate":
            data = data[: int(rng.integers(0, len(data)))]
        elif kind == "flip":
            for _ in range(int(rng.integers(1, 6))):
                end = 128 if rng.random() < 0.5 else len(data)  # the header, or anywhere
                i = int(rng.integers(0, end))
                data[i] = int(rng.integers(0, 256))
        else:  # a header that declares far more rows than the file holds
            rows = str(arr.shape[0]).encode()
            big = str(int(rng.choice([10**6, 10**9, 10**12]))).encode()
            data = bytearray(bytes(data).replace(b"(" + rows + b",", b"(" + big + b",", 1))
        path.write_bytes(bytes(data))
        return
    out = arr.copy()
    if kind == "shape":
        choice = int(rng.integers(5))
        out = [out[:, :-1], out[None], out.T, out[:0], out.reshape(-1)][choice]
    elif kind == "dtype":
        out = out.astype([np.float16, np.float64, np.int32, np.complex64, np.bool_][
            int(rng.integers(5))
        ])
    elif kind in ("values", "huge"):
        flat = out.reshape(-1)
        idx = rng.integers(0, flat.size, int(rng.integers(1, 20)))
        pool = [np.nan, np.inf, -np.inf] if kind == "values" else [1e30, -1e12, 3e38]
        flat[idx] = rng.choice(pool, idx.size)
    else:  # an object array: np.save pickles it, np.load must refuse it
        out = np.array([out, "x"], dtype=object)
        _save(path, out, allow_pickle=True)
        return
    _save(path, out)


def run_cli(argv: list[str]) -> tuple[int, str]:
    from bmocap_jax.cli.main import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        status = main(argv)
    return status, err.getvalue()


def _address_space() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmSize")


def fuzz_child(samples: Path, out: Path, seed: int, count: int) -> dict:
    """Start JAX and the codec, limit the address space to what the process holds + HEADROOM,
    then run every mutant through the CLI."""
    import resource

    features = layout.load_features(samples, "000000")
    joints = layout.load_joints(samples, "012314")
    # compile both commands on the unmutated files first (the valid mutants keep their shapes)
    _save(out / "features.npy", features)
    _save(out / "joints.npy", joints)
    base = [
        run_cli(["features", "decode", str(out / "features.npy"), str(out / "f_out.npy")]),
        run_cli(["features", "encode", str(out / "joints.npy"), str(out / "j_out.npy")]),
    ]
    limit = _address_space() + HEADROOM
    resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))
    crashes = [f"unmutated file: exit {s}: {e}" for s, e in base if s != 0]
    try:  # the limit is in force: twice the headroom cannot be had
        np.empty(2 * HEADROOM, np.uint8)
        crashes.append("the address-space limit is not in force")
    except MemoryError:
        pass
    rng = np.random.default_rng(seed)
    outcomes: dict[str, int] = {}
    t0 = time.perf_counter()
    for i in range(count):
        kind = KINDS[i % len(KINDS)]
        is_joints = bool(i % 2)
        source = joints if is_joints else features
        path = out / f"m{i:03d}_{kind}_{'joints' if is_joints else 'features'}.npy"
        mutate(rng, source, path, kind)
        result = out / f"m{i:03d}_out.npy"
        command = "encode" if is_joints else "decode"
        try:
            status, err = run_cli(["features", command, str(path), str(result)])
        except BaseException as exc:  # MemoryError under the limit, or any other escape
            crashes.append(f"{path.name}: {type(exc).__name__}: {str(exc)[:300]}")
            outcomes["crash"] = outcomes.get("crash", 0) + 1
            continue
        if status == 0:
            got = np.load(result)
            want = (len(source) - 1, 263) if is_joints else (len(source), 22, 3)
            if got.shape != want or not np.isfinite(got).all():
                crashes.append(f"{path.name}: output {got.shape}, finite {np.isfinite(got).all()}")
            outcome = "valid"
        else:
            lines = err.strip().splitlines()
            if status != 2 or len(lines) != 1 or path.name not in lines[0]:
                crashes.append(f"{path.name}: exit {status}: {err[-400:]}")
            if result.exists():
                crashes.append(f"{path.name}: refused, but {result.name} was written")
            outcome = "refused"
        outcomes[outcome] = outcomes.get(outcome, 0) + 1
    return {"outcomes": outcomes, "crashes": crashes, "seconds": time.perf_counter() - t0}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_AS and /proc: Linux")
def test_mutated_arrays_fail_cleanly_under_a_memory_limit(humanml3d_samples, tmp_path):
    proc = subprocess.run(
        [sys.executable, __file__, str(humanml3d_samples), str(tmp_path), "20261215", str(COUNT)],
        capture_output=True,
        text=True,
        timeout=180,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["crashes"] == [], result
    outcomes = result["outcomes"]
    assert sum(outcomes.values()) == COUNT
    # the float16/float64 dtypes and some byte flips stay valid; everything else is refused
    assert outcomes.get("valid", 0) >= 1 and outcomes.get("refused", 0) >= COUNT // 2, outcomes


def test_a_forged_header_is_refused_before_reading(tmp_path):
    """A header that declares 10^12 rows is refused from the file size alone, naming both."""
    arr = np.zeros((10, 263), np.float32)
    path = tmp_path / "forged.npy"
    data = _save(path, arr).replace(b"(10, 263)", b"(1000000000000, 263)", 1)
    path.write_bytes(data)
    with pytest.raises(layout.DataError, match=r"forged.npy: its header declares an array of "
                       r"shape \(1000000000000, 263\) \(1052000000000000 bytes\) but the file "
                       r"holds \d+ bytes after it"):
        layout.load_npy(path)
    arr[3, 7] = 2e4
    _save(path, arr)
    with pytest.raises(layout.DataError, match=r"beyond ±10000 .* in 1 frames \(first: \[3\]\)"):
        layout.load_feature_file(path)


if __name__ == "__main__":
    samples_dir, out_dir, seed_text, count_text = sys.argv[1:5]
    summary = fuzz_child(Path(samples_dir), Path(out_dir), int(seed_text), int(count_text))
    print(json.dumps(summary))
