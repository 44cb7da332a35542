"""GPU speed at the paper's scale: the tokenizer and generator train steps in float32 and
bfloat16, and synthesis throughput, with the projected wall time of the paper's runs.

    python benchmarks/bench_gpu.py [--out FILE.json] [--iters 10] [--parts tokenizer,synth]
    python benchmarks/bench_gpu.py --force-cpu --tiny    # the same code at tiny sizes on a CPU

1. Tokenizer train step (tokenizer.steps.train_step, jitted, state donated) at the `paper`
   preset: batch 256 windows x 64 frames, width = code dim = 512, depth 3, K 2048, AdamW; once
   with model.compute_dtype=float32 and once with bfloat16 (params, optimizer state, codebook
   and loss float32 in both). Projected: the paper's 500k steps.
2. Generator train step (generator.steps.train_step) at the `paper` widths (embed 1024, 9 + 9
   layers, 16 heads, block 51, dropout 0.1, pkeep 0.5), batch 128 x 51 random tokens, K 2048
   (the paper's tokenizer; --generator-codes 512 is T2M-GPT's); both dtypes. Projected: 300k
   steps.
3. Synthesis (`bmocap synth`'s library call, as benchmarks/bench_synth.py runs it): the
   embedded dataset's clips, a cold run (compilation included) and a warm run into a new folder,
   paper evolution settings, the Akhter & Black prior (--prior-dir, $BMOCAP_POSE_PRIOR_DIR or
   ../shared/data/pose_prior; the built-in fallback prior, announced, when none is found), no
   trajectory model (still root). Projected: 64 x HumanML3D's 4,117,224 feature frames = 263.5
   million synthetic frames.

Each step is timed as the median of --iters calls after 2 warm-up calls (compile timed apart);
memory is XLA's own account of the compiled step (arguments + outputs + temporaries - aliased).
On GPU, float32 matmuls and convolutions follow JAX's default precision (which may use TF32 on
recent NVIDIA GPUs; the machine line prints the setting). Without a GPU
(jax.default_backend() != 'gpu') the script says so and exits 0, unless --force-cpu. A part that
fails (e.g. out of memory) is reported in its row and the others still run. Not yet run on a
GPU: expected a few minutes, mostly compilation; --force-cpu --tiny takes about a minute.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._synth_common import machine, prior_dir, table  # noqa: E402
from benchmarks.bench_generator import random_batch, train_flops  # noqa: E402
from benchmarks.bench_tokenizer import FLOPS_PER_STEP, _median_time  # noqa: E402

DTYPES = ("float32", "bfloat16")
PARTS = ("tokenizer", "generator", "synth")
HUMANML3D_FRAMES = 4_117_224  # benchmarks/bench_synth.py: originals and mirrors
SYNTH_FRAMES = 64 * HUMANML3D_FRAMES  # the paper's 64x HumanML3D
# --tiny: the same code at sizes a CPU runs in seconds
TINY_TOKENIZER = ["model.width=16", "model.code_dim=8", "model.num_codes=32", "model.depth=1",
                  "data.batch_size=4", "data.window=16"]
TINY_GENERATOR = ["model.num_codes=16", "model.embed_dim=32", "model.num_layers=1",
                  "model.n_head=2", "model.clip_dim=8", "model.block_size=9", "data.batch_size=4"]
TINY_SYNTH = {"clips": 14, "multiplier": 0.5}


def device_line() -> str:
    import jax

    d = jax.devices()[0]
    return (f"{jax.default_backend()} {getattr(d, 'device_kind', d.platform)} "
            f"x {jax.device_count()}; JAX {jax.__version__}; "
            f"default matmul precision {jax.config.jax_default_matmul_precision or 'default'}")


def _memory_mb(compiled) -> float | None:
    try:
        m = compiled.memory_analysis()
        total = (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
                 - m.alias_size_in_bytes)
        return total / 2**20
    except Exception:  # not every backend reports it
        return None


def _time_step(step, state, batch, iters: int) -> dict:
    """Compile `step` for (state, batch), then the median seconds per call (state donated)."""
    import jax

    t = time.perf_counter()
    compiled = step.lower(state, batch).compile()
    compile_s = time.perf_counter() - t
    holder = {"state": state}

    def run() -> None:
        holder["state"], metrics = compiled(holder["state"], batch)
        jax.block_until_ready(metrics["loss"])

    step_s = _median_time(run, iters, warmup=2)
    loss = float(jax.device_get(compiled(holder["state"], batch)[1]["loss"]))
    return {"compile_s": compile_s, "step_s": step_s, "memory_mb": _memory_mb(compiled),
            "final_loss": loss}


def tokenizer_row(dtype: str, args) -> dict:
    from bmocap_jax.configs import tokenizer as tc

    cfg = tc.apply_overrides(
        tc.PAPER, [*(TINY_TOKENIZER if args.tiny else []), f"model.compute_dtype={dtype}"]
    )
    return tokenizer_step_row(cfg, args.iters)


def tokenizer_step_row(cfg, iters: int) -> dict:
    """The timing row of one tokenizer config's jitted train step (random windows)."""
    from functools import partial

    import jax
    import jax.numpy as jnp

    from bmocap_jax.configs import tokenizer as tc
    from bmocap_jax.infra.state import count_params
    from bmocap_jax.tokenizer import steps

    dtype = cfg.model.compute_dtype
    b, w = cfg.data.batch_size, cfg.data.window
    model = steps.build_model(cfg.model, cfg.quantizer)
    tx = steps.make_optimizer(cfg.optim, cfg.run.steps)
    state = jax.jit(lambda: steps.init_state(model, tx, cfg.run.seed, w))()
    step = jax.jit(
        partial(steps.train_step, model=model, tx=tx, loss=cfg.loss, seed=cfg.run.seed,
                schedule=steps.learning_rate_schedule(cfg.optim, cfg.run.steps)),
        donate_argnums=0,
    )
    batch = {"features": jax.random.normal(jax.random.key(1), (b, w, cfg.model.input_dim)),
             "source": jnp.zeros((b,), jnp.int32)}
    row = {"part": "tokenizer", "dtype": dtype, "batch": f"{b} x {w} frames",
           "params": count_params(state.params), "paper_steps": tc.PAPER.run.steps,
           "sizes": f"width {cfg.model.width}, K {cfg.model.num_codes}, depth {cfg.model.depth}"}
    row.update(_time_step(step, state, batch, iters))
    flops = FLOPS_PER_STEP * (b / 32) * (w / 64) * (cfg.model.width / 512) ** 2
    row["tflop_s"] = flops / row["step_s"] / 1e12  # scaled from the 32 x 64, width 512 count
    return row


def generator_row(dtype: str, args) -> dict:
    from bmocap_jax.configs import generator as gc

    cfg = gc.apply_overrides(gc.PAPER, [f"model.num_codes={args.generator_codes}",
                                        *(TINY_GENERATOR if args.tiny else []),
                                        f"model.compute_dtype={dtype}"])
    return generator_step_row(cfg, args.iters)


def generator_step_row(cfg, iters: int) -> dict:
    """The timing row of one generator config's jitted train step (random tokens)."""
    from functools import partial

    import jax

    from bmocap_jax.configs import generator as gc
    from bmocap_jax.generator import steps as gsteps
    from bmocap_jax.infra.state import count_params

    dtype = cfg.model.compute_dtype
    m = cfg.model
    sizes = {"num_codes": m.num_codes, "embed_dim": m.embed_dim, "clip_dim": m.clip_dim,
             "block_size": m.block_size, "num_layers": m.num_layers, "n_head": m.n_head,
             "fc_rate": m.fc_rate}
    model, tx = gsteps.build_model(m), gsteps.make_optimizer(cfg.optim)
    state = jax.jit(lambda: gsteps.init_state(model, tx, cfg.run.seed))()
    step = jax.jit(
        partial(gsteps.train_step, model=model, tx=tx, seed=cfg.run.seed, pkeep=cfg.data.pkeep,
                schedule=gsteps.learning_rate_schedule(cfg.optim)),
        donate_argnums=0,
    )
    batch = jax.device_put(random_batch(sizes, cfg.data.batch_size))
    row = {"part": "generator", "dtype": dtype,
           "batch": f"{cfg.data.batch_size} x {m.block_size} tokens",
           "params": count_params(state.params), "paper_steps": gc.PAPER.run.steps,
           "sizes": f"embed {m.embed_dim}, {m.num_layers} + {m.num_layers} layers, "
                    f"{m.n_head} heads, K {m.num_codes}"}
    row.update(_time_step(step, state, batch, iters))
    row["tflop_s"] = train_flops(sizes, cfg.data.batch_size) / row["step_s"] / 1e12
    return row


def _prior(folder: Path | None):
    from bmocap_jax.stages import pose_prior

    folder = folder or prior_dir()
    if folder.is_dir():
        return pose_prior.load_pose_prior(folder), f"Akhter & Black ({folder})"
    print(f"note: no pose-prior folder at {folder}; timing with the built-in fallback cone prior "
          "(--prior-dir DIR for the paper's)", file=sys.stderr)
    return pose_prior.fallback_prior(), "built-in fallback (not the paper's prior)"


def synth_rows(args) -> list[dict]:
    import dataclasses

    from bmocap_jax.data import toy
    from bmocap_jax.stages import synth
    from bmocap_jax.synthesis import pipeline

    clips = TINY_SYNTH["clips"] if args.tiny else args.synth_clips
    multiplier = TINY_SYNTH["multiplier"] if args.tiny else args.synth_multiplier
    prior, prior_name = _prior(args.prior_dir)
    cfg = dataclasses.replace(
        synth.SynthConfig(), synthesis=pipeline.SynthesisParams(multiplier=multiplier)
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        toy.write_toy_dataset(tmp / "toy", clips=clips, seed=0, holdout=(), progress=False)
        for name in ("cold", "warm"):
            t = time.perf_counter()
            s = synth.synthesize_dataset(tmp / "toy", tmp / name, cfg, prior, None, progress=False)
            seconds = time.perf_counter() - t
            rows.append({"part": "synthesis", "dtype": name, "seconds": seconds,
                         "batch": f"{clips} clips x {multiplier:g}", "frames": s["frames"],
                         "source_frames": s["source_frames"], "retention": s["retention"],
                         "frames_s": s["frames"] / seconds, "paper_frames": SYNTH_FRAMES,
                         "prior": prior_name, "trajectory": "none (still root)"})
    return rows


def _guarded(fn, part: str, dtype: str, *a) -> list[dict]:
    try:
        out = fn(*a)
        return out if isinstance(out, list) else [out]
    except Exception as exc:  # e.g. out of memory at the paper's batch: report it, go on
        traceback.print_exc(file=sys.stderr)
        return [{"part": part, "dtype": dtype, "error": f"{type(exc).__name__}: {exc}"[:300]}]


def _figure(x: float) -> str:
    """Whole numbers with thousands separators from 10 up, two significant digits below."""
    return f"{x:,.0f}" if x >= 10 else f"{x:.2g}"


def _hours(seconds: float) -> str:
    return f"{seconds / 3600:,.1f} h" if seconds >= 3600 else f"{seconds / 60:,.1f} min"


def render(rows: list[dict]) -> str:
    """One Markdown table: steps/s (frames/s for synthesis) and the paper run's wall time."""
    step32 = {r["part"]: r["step_s"] for r in rows if r.get("dtype") == "float32" and "step_s" in r}
    out = []
    for r in rows:
        if "error" in r:
            out.append((r["part"], r["dtype"], "", "failed", "", "", "", "", r["error"]))
        elif r["part"] == "synthesis":
            out.append((r["part"], r["dtype"], r["batch"], f"{r['frames_s']:,.0f} frames/s",
                        f"{r['seconds']:.1f} s total", "", "",
                        _hours(r["paper_frames"] / r["frames_s"]),
                        f"{r['frames']:,} frames, retention {r['retention']:.1%}; "
                        f"prior {r['prior']}; trajectory {r['trajectory']}"))
        else:
            speedup = step32.get(r["part"], float("nan")) / r["step_s"]
            mem = "" if r["memory_mb"] is None else f"{_figure(r['memory_mb'])} MB"
            out.append((r["part"], r["dtype"], r["batch"], f"{1 / r['step_s']:,.2f} steps/s",
                        f"{r['step_s'] * 1e3:,.1f} ms ({r['compile_s']:.0f} s compile)",
                        f"{speedup:.2f}x", mem,
                        _hours(r["paper_steps"] * r["step_s"]) + f" ({r['paper_steps']:,} steps)",
                        f"{r['sizes']}; {_figure(r['params'] / 1e6)} M params; "
                        f"{_figure(r['tflop_s'])} TFLOP/s; loss {r['final_loss']:.4f}"))
    header = ("part", "dtype", "batch", "speed", "per step", "vs float32", "memory",
              "projected paper run", "notes")
    return table(out, header)


def no_gpu_stop(args, report: dict) -> bool:
    """True (after saying so and writing `report` to --out) when there is no GPU to time and
    --force-cpu was not given."""
    import jax

    if jax.default_backend() == "gpu" or args.force_cpu:
        return False
    print(f"no GPU present (JAX backend {jax.default_backend()!r}): nothing timed; "
          "--force-cpu --tiny runs the same code on the CPU")
    if args.out:
        args.out.write_text(json.dumps(report, indent=1) + "\n")
    return True


def parse(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--parts", default=",".join(PARTS),
                        help=f"comma-separated subset of {','.join(PARTS)}")
    parser.add_argument("--generator-codes", type=int, default=2048,
                        help="the generator's K (2048: the paper's tokenizer; 512: T2M-GPT's)")
    parser.add_argument("--synth-clips", type=int, default=280)
    parser.add_argument("--synth-multiplier", type=float, default=4.0)
    parser.add_argument("--prior-dir", type=Path, default=None)
    parser.add_argument("--force-cpu", action="store_true",
                        help="run on the CPU (with --tiny: a smoke run of this script)")
    parser.add_argument("--tiny", action="store_true", help="tiny sizes (seconds on a CPU)")
    args = parser.parse_args(argv)
    args.parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = sorted(set(args.parts) - set(PARTS))
    if unknown:
        parser.error(f"unknown parts {unknown}; choose from {', '.join(PARTS)}")
    return args


def main(argv=None) -> int:
    args = parse(argv)
    if args.force_cpu:
        if "jax" in sys.modules:  # called in-process (a test): too late for the environment
            sys.modules["jax"].config.update("jax_platforms", "cpu")
        else:
            os.environ["JAX_PLATFORMS"] = "cpu"
    import jax

    print(f"machine: {machine()}; device: {device_line()}")
    report = {"machine": machine(), "device": device_line(), "backend": jax.default_backend(),
              "tiny": args.tiny, "rows": []}
    if no_gpu_stop(args, report):
        return 0
    rows = []
    for dtype in DTYPES:
        if "tokenizer" in args.parts:
            rows += _guarded(tokenizer_row, "tokenizer", dtype, dtype, args)
    for dtype in DTYPES:
        if "generator" in args.parts:
            rows += _guarded(generator_row, "generator", dtype, dtype, args)
    if "synth" in args.parts:
        rows += _guarded(synth_rows, "synthesis", "cold", args)
    print(render(rows))
    report["rows"] = rows
    if args.out:
        args.out.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
