"""benchmarks/bench_gpu.py: without a GPU it says so and exits 0; --force-cpu --tiny runs the
timed code itself at tiny sizes (one part here, to stay within seconds)."""

import json
import sys
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import bench_gpu  # noqa: E402


def test_without_a_gpu_it_says_so_and_exits_0(tmp_path, capsys):
    if jax.default_backend() == "gpu":
        return  # the test machines have none; on a GPU the full run is the benchmark itself
    assert bench_gpu.main(["--out", str(tmp_path / "r.json")]) == 0
    out = capsys.readouterr().out
    assert "machine: " in out and "no GPU present" in out
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["rows"] == [] and report["backend"] == jax.default_backend()


def test_force_cpu_tiny_times_both_dtypes_and_projects_the_paper_run(tmp_path, capsys):
    out_json = tmp_path / "r.json"
    argv = ["--force-cpu", "--tiny", "--parts", "generator", "--iters", "1", "--out", str(out_json)]
    assert bench_gpu.main(argv) == 0
    out = capsys.readouterr().out
    assert "machine: " in out and "device: " in out
    rows = json.loads(out_json.read_text())["rows"]
    assert [(r["part"], r["dtype"]) for r in rows] == [("generator", "float32"),
                                                      ("generator", "bfloat16")]
    for r in rows:
        assert "error" not in r and r["step_s"] > 0 and r["paper_steps"] == 300_000
    assert "steps/s" in out and "(300,000 steps)" in out
