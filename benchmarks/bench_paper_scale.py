"""Time and memory of every experiment at the `paper` scale on one GPU, from short runs.

    python benchmarks/bench_paper_scale.py [--iters 200] [--out FILE.json] [--prior-dir DIR]
    python benchmarks/bench_paper_scale.py --force-cpu --tiny --iters 3   # the same code on a CPU

Each experiments/*.py is planned at `paper` scale (stages.experiment.Plan; its real inputs are
placeholders, nothing is read) and its training jobs are collected: tokenizers (500k steps),
generators (300k), the trajectory model (100k) and the synthetic set (64x HumanML3D's frames).
Every distinct train-step shape is compiled once and timed over --iters steps (median, on
random batches: the device's throughput, the input pipeline apart), with XLA's memory account of
the compiled step; the trajectory model trains --iters steps on the embedded dataset (its
log's seconds); synthesis runs on the embedded dataset (bench_gpu.synth_rows, warm frames/s).
The estimate is steps x seconds per step for each job; an experiment's "alone" time counts all
its jobs, "in order" only those no earlier experiment (by ORDER) has trained. Evaluations
(minutes each) are not counted. Without a GPU (jax.default_backend() != 'gpu') the script
says so and exits 0, unless --force-cpu. --tiny plans the `tiny` scale instead (seconds).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._synth_common import machine, table  # noqa: E402
from benchmarks.bench_gpu import (  # noqa: E402
    HUMANML3D_FRAMES,
    _guarded,
    _hours,
    device_line,
    generator_step_row,
    no_gpu_stop,
    synth_rows,
    tokenizer_step_row,
)

PLACEHOLDERS = dict(data="HumanML3D", evaluator="t2m_evaluator", motionx="motionx",
                    t2mgpt_vq="net_last.pth", t2mgpt_transformer="net_best_fid.pth",
                    clip="ViT-B-32.pt")


def plan_jobs(scale_name: str) -> tuple[list, dict[str, list]]:
    """(every experiment module by ORDER, {experiment: its training jobs, first use first})."""
    from bmocap_jax.stages import experiment as ex

    scale = ex.scale_config(scale_name)
    placeholders = {k: Path(v) for k, v in PLACEHOLDERS.items()}
    if scale_name != "paper":
        placeholders = {}
    plan = ex.Plan(scale, ex.Inputs(**placeholders))
    modules = sorted((ex.load_experiment(p) for p in (REPO / "experiments").glob("*.py")),
                     key=lambda m: m.ORDER)
    trains = {}
    for module in modules:
        seen: dict[str, object] = {}
        for job in module.members(plan).values():
            _collect(job, seen)
        trains[module.NAME] = list(seen.values())
    return modules, trains


def _collect(job, seen: dict) -> None:
    for _, dep in job.inputs:
        _collect(dep, seen)
    p = job.params
    trained = job.kind in ("tokenizer", "generator", "trajectory") and "config" in p
    if (trained or (job.kind == "synthetic" and "multiplier" in p)) and job.name not in seen:
        seen[job.name] = job


def step_key(job) -> str:
    """Jobs whose train steps cost the same (configs equal but for ratio, seed and steps)."""
    cfg = job.params["config"]
    if job.kind == "tokenizer":
        shape = {"model": cfg["model"], "quantizer": cfg["quantizer"],
                 "batch": [cfg["data"]["batch_size"], cfg["data"]["window"]]}
    elif job.kind == "generator":
        shape = {"model": cfg["model"], "batch": cfg["data"]["batch_size"]}
    else:
        shape = {"model": cfg["model"], "data": cfg["data"]}
    return job.kind + ":" + json.dumps(shape, sort_keys=True)


def trajectory_row(job, iters: int, toy_root: Path) -> dict:
    """Train the trajectory config `iters` steps on the embedded data; seconds per step from
    its log (first logged step, after compiling, to the last)."""
    from bmocap_jax.configs import base as config_base
    from bmocap_jax.configs.trajectory import TrajectoryConfig
    from bmocap_jax.infra.logging import read_jsonl
    from bmocap_jax.stages import trajectory as driver

    cfg = config_base.from_dict(TrajectoryConfig, job.params["config"])
    every = max(iters // 4, 1)
    cfg = config_base.apply_overrides(cfg, [f"run.log_every={every}",
                                            f"run.checkpoint_every={cfg.run.steps}"])
    with tempfile.TemporaryDirectory() as tmp:
        driver.train(cfg, Path(tmp), toy_root, progress=False, max_steps=every * 4 + 1)
        log = [r for r in read_jsonl(Path(tmp) / driver.LOG) if "seconds" in r]
    first, last = log[0], log[-1]
    step_s = (last["seconds"] - first["seconds"]) / max(last["step"] - first["step"], 1)
    return {"step_s": step_s, "memory_mb": None, "compile_s": first["seconds"]}


def measure(trains: dict[str, list], iters: int, args) -> dict[str, dict]:
    """{step key or 'synthesis': timing row} for every distinct job shape."""
    from bmocap_jax.configs import base as config_base
    from bmocap_jax.configs.generator import GeneratorConfig
    from bmocap_jax.configs.tokenizer import TokenizerConfig
    from bmocap_jax.data import toy

    rows: dict[str, dict] = {}
    jobs = {j.name: j for js in trains.values() for j in js}
    with tempfile.TemporaryDirectory() as tmp:
        toy_root = Path(tmp) / "toy"
        for job in jobs.values():
            if job.kind == "synthetic":
                if "synthesis" not in rows:
                    rows["synthesis"] = (synth_rows(args)[-1] if not args.no_synth  # warm run
                                         else {"error": "not timed (--no-synth)"})
                continue
            key = step_key(job)
            if key in rows:
                continue
            if job.kind == "tokenizer":
                cfg = config_base.from_dict(TokenizerConfig, job.params["config"])
                row = _guarded(tokenizer_step_row, "tokenizer", "", cfg, iters)[0]
            elif job.kind == "generator":
                cfg = config_base.from_dict(GeneratorConfig, job.params["config"])
                row = _guarded(generator_step_row, "generator", "", cfg, iters)[0]
            else:
                if not toy_root.is_dir():
                    toy.write_toy_dataset(toy_root, clips=60, seed=0, progress=False)
                row = _guarded(trajectory_row, "trajectory", "", job, iters, toy_root)[0]
            rows[key] = row
    return rows


def job_estimate(job, rows: dict[str, dict]) -> dict:
    if job.kind == "synthetic":
        r = rows["synthesis"]
        frames = job.params["multiplier"] * HUMANML3D_FRAMES
        what = f"synthesis, {frames / 1e6:,.1f} M frames"
        if "error" in r:
            return {"seconds": None, "memory_mb": None, "what": what, "error": r["error"]}
        return {"seconds": frames / r["frames_s"], "memory_mb": None, "what": what}
    r = rows[step_key(job)]
    steps = job.params["config"]["run"]["steps"]
    cfg = job.params["config"]
    what = f"{job.kind}, {steps:,} steps"
    if job.kind in ("tokenizer", "generator"):
        what += f", K {cfg['model']['num_codes']}"
    if "error" in r:
        return {"seconds": None, "memory_mb": None, "what": what, "error": r["error"]}
    return {"seconds": steps * r["step_s"], "memory_mb": r.get("memory_mb"), "what": what,
            "step_s": r["step_s"]}


def estimates(modules, trains, rows) -> list[dict]:
    done: set[str] = set()
    out = []
    for module in modules:
        jobs = trains[module.NAME]
        parts = [job_estimate(j, rows) for j in jobs]
        new = [e for j, e in zip(jobs, parts) if j.name not in done]
        done |= {j.name for j in jobs}

        def total(items):
            if any(e["seconds"] is None for e in items):
                return None
            return sum(e["seconds"] for e in items)

        mems = [e["memory_mb"] for e in parts if e.get("memory_mb") is not None]
        out.append({"experiment": module.NAME, "jobs": len(jobs), "new_jobs": len(new),
                    "alone_s": total(parts), "in_order_s": total(new),
                    "peak_step_memory_mb": max(mems) if mems else None,
                    "parts": [e["what"] for e in parts]})
    return out


def render(rows_out: list[dict]) -> str:
    lines = []
    for r in rows_out:
        lines.append((r["experiment"], str(r["jobs"]), str(r["new_jobs"]),
                      "-" if r["alone_s"] is None else _hours(r["alone_s"]),
                      "-" if r["in_order_s"] is None else _hours(r["in_order_s"]),
                      "-" if r["peak_step_memory_mb"] is None
                      else f"{r['peak_step_memory_mb']:,.0f} MB",
                      "; ".join(r["parts"])))
    total = [r["in_order_s"] for r in rows_out]
    if all(t is not None for t in total):
        lines.append(("all, in order", "", "", "", _hours(sum(total)), "", ""))
    header = ("experiment", "training jobs", "not trained before", "alone", "in order",
              "peak step memory", "jobs")
    return table(lines, header)


def parse(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iters", type=int, default=200, help="timed steps per job shape")
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    parser.add_argument("--prior-dir", type=Path, default=None)
    parser.add_argument("--synth-clips", type=int, default=280)
    parser.add_argument("--synth-multiplier", type=float, default=4.0)
    parser.add_argument("--force-cpu", action="store_true")
    parser.add_argument("--tiny", action="store_true", help="plan the tiny scale (seconds)")
    parser.add_argument("--no-synth", action="store_true", help="do not time synthesis")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    if args.force_cpu:
        if "jax" in sys.modules:
            sys.modules["jax"].config.update("jax_platforms", "cpu")
        else:
            os.environ["JAX_PLATFORMS"] = "cpu"
    import jax

    print(f"machine: {machine()}; device: {device_line()}")
    report = {"machine": machine(), "device": device_line(), "backend": jax.default_backend(),
              "scale": "tiny" if args.tiny else "paper", "iters": args.iters}
    if no_gpu_stop(args, report):
        return 0
    t = time.perf_counter()
    modules, trains = plan_jobs(report["scale"])
    rows = measure(trains, args.iters, args)
    out = estimates(modules, trains, rows)
    print(render(out))
    print(f"({time.perf_counter() - t:.0f} s of measuring)")
    report.update({"steps": {k: v for k, v in rows.items()}, "experiments": out})
    if args.out:
        args.out.write_text(json.dumps(report, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
