"""benchmarks/bench_gpu.py: without a GPU it says so and exits 0; --force-cpu --tiny runs the
timed code itself at tiny sizes (one part here, to stay within seconds)."""

import json
import sys
from pathlib import Path

import jax
import pytest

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


def test_paper_scale_without_a_gpu_says_so_and_exits_0(tmp_path, capsys):
    from benchmarks import bench_paper_scale as bps

    if jax.default_backend() == "gpu":
        return
    assert bps.main(["--out", str(tmp_path / "r.json")]) == 0
    assert "no GPU present" in capsys.readouterr().out
    assert json.loads((tmp_path / "r.json").read_text())["scale"] == "paper"


def test_paper_scale_estimates_count_each_job_once_in_order():
    """benchmarks/bench_paper_scale.py: the paper-scale plan's training jobs, and estimates of
    steps x seconds per step (timings given here; the timing code is bench_gpu's, above)."""
    from benchmarks import bench_paper_scale as bps

    modules, trains = bps.plan_jobs("paper")
    jobs = {j.name: j for js in trains.values() for j in js}
    kinds = sorted(j.kind for j in jobs.values())
    # T2M-GPT's tokenizer and generator are released checkpoints: not trained here. Tokenizers:
    # K 1024..32768 at 1:1 (K 2048 at 1:1 is also the OOD table's), ours at 1:2, 1:0 and 1:4.
    # Generators: our fine-tune of T2M-GPT's transformer and its control (on T2M-GPT's tokens).
    assert kinds.count("tokenizer") == 6 + 3 and kinds.count("generator") == 2
    assert kinds.count("trajectory") == 1 and kinds.count("synthetic") == 1
    step_s = {"tokenizer": 0.5, "generator": 2.0, "trajectory": 0.1}
    rows = {bps.step_key(j): {"step_s": step_s[j.kind], "memory_mb": 100.0}
            for j in jobs.values() if j.kind != "synthetic"}
    rows["synthesis"] = {"frames_s": 1000.0}
    out = {r["experiment"]: r for r in bps.estimates(modules, trains, rows)}
    synth = 64 * bps.HUMANML3D_FRAMES / 1000.0
    assert out["synthetic_data"]["alone_s"] == pytest.approx(100_000 * 0.1 + synth)
    assert out["generation"]["in_order_s"] == pytest.approx(2 * 300_000 * 2.0)
    assert out["continuation"]["new_jobs"] == 0  # the generation table's generators
    total = sum(r["in_order_s"] for r in out.values())
    want = sum(300_000 * 2.0 if j.kind == "generator" else 500_000 * 0.5
               for j in jobs.values() if j.kind in ("generator", "tokenizer"))
    assert total == pytest.approx(want + 100_000 * 0.1 + synth)
    assert "all, in order" in bps.render(list(out.values()))
