"""Tokenizer speed and memory: the JAX VQ-VAE train step vs the PyTorch version of the same model.

    python benchmarks/bench_tokenizer.py [--iters 7] [--batch 32] [--window 64] [--codes 2048]

The `paper` widths (width = code dim = 512, depth 3, K = 2048, 19.4 M parameters); a train step
is forward + smooth-L1 reconstruction + 0.5 x ric term + 0.02 x commitment, backward and AdamW
(2e-4, betas 0.9/0.99), on one batch of 32 windows of 64 frames. The JAX side is what
`bmocap tokenizer train` runs: `stages.tokenizer.compiled_step` (compiled before the train state
exists, the compiler's freed heap handed back) on `fresh_state`. The PyTorch side is the torch
module written for the parity tests (tests/torch_reference/t2mgpt.py), run with 2 intra-op
threads (T2M-GPT's own code measured 0.70 s per step on this kind of machine). Each framework
runs in its own process so peak memory (max RSS) is its own, read after the train steps and again
after the tokenisation. Prints one Markdown table.
Runtime: about 2 minutes.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# PyTorch's work for this configuration (32 x 64 frames, paper widths); the JAX step does about
# 5% less (its upsampling convolutions run at the input's resolution), so its figure is
# PyTorch-equivalent throughput
FLOPS_PER_STEP = 107e9


def _median_time(fn, iters: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def worker_jax(args) -> dict:
    import jax
    import numpy as np

    from bmocap_jax.configs import tokenizer as tc
    from bmocap_jax.infra import host_memory, sharding
    from bmocap_jax.stages import tokenizer as driver
    from bmocap_jax.tokenizer import steps

    # what `bmocap tokenizer train` runs: the step compiled before the state exists
    cfg = tc.apply_overrides(tc.PAPER, [f"model.num_codes={args.codes}",
                                        f"data.batch_size={args.batch}",
                                        f"data.window={args.window}"])
    mesh = sharding.training_mesh(1, args.batch)
    step = driver.compiled_step(cfg, mesh)
    state = jax.block_until_ready(
        jax.device_put(driver.fresh_state(cfg), sharding.replicated(mesh)))
    host_memory.release_free_memory()
    run = sharding.put_replicated(driver.run_values(cfg), mesh)
    noise = np.random.default_rng(1).standard_normal((args.batch, args.window, 263), np.float32)
    batch = sharding.put_batch({"features": noise, "source": np.zeros((args.batch,), np.int32)},
                               mesh)
    holder = {"state": state}

    def run_step():
        holder["state"], metrics = step(holder["state"], batch, run)
        jax.block_until_ready(metrics["loss"])

    t_step = _median_time(run_step, args.iters)
    train_peak = _peak_rss_mb()
    model = steps.build_model(cfg.model, cfg.quantizer)
    variables = holder["state"].variables()
    x = np.random.default_rng(2).standard_normal((32, 196, 263), np.float32)
    t_enc = _median_time(
        lambda: jax.block_until_ready(steps.encode(variables, x, None, model)), args.iters
    )
    return {"step_s": t_step, "encode_frames_s": 32 * 196 / t_enc, "devices": str(jax.devices()[0]),
            "train_peak_rss_mb": train_peak, "peak_rss_mb": _peak_rss_mb()}


def worker_torch(args) -> dict:
    import torch

    sys.path.insert(0, str(REPO))
    from tests.torch_reference import t2mgpt as ref

    torch.set_num_threads(2)
    torch.manual_seed(0)
    model = ref.HumanVQVAE(num_codes=args.codes, width=512, code_dim=512)
    step = ref.make_vq_train_step(model)
    x = torch.randn(args.batch, args.window, 263)
    t_step = _median_time(lambda: step(x), args.iters)
    train_peak = _peak_rss_mb()
    model.eval()
    xe = torch.randn(32, 196, 263)
    with torch.no_grad():
        t_enc = _median_time(lambda: model.encode(xe), args.iters)
    return {
        "step_s": t_step,
        "encode_frames_s": 32 * 196 / t_enc,
        "threads": torch.get_num_threads(),
        "train_peak_rss_mb": train_peak,
        "peak_rss_mb": _peak_rss_mb(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iters", type=int, default=7)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--window", type=int, default=64)
    parser.add_argument("--codes", type=int, default=2048)
    parser.add_argument("--worker", choices=("jax", "torch"), default=None)
    args = parser.parse_args()
    if args.worker is not None:
        print(json.dumps(worker_jax(args) if args.worker == "jax" else worker_torch(args)))
        return
    results = {}
    for name in ("jax", "torch"):
        cmd = [
            sys.executable,
            __file__,
            "--worker",
            name,
            "--iters",
            str(args.iters),
            "--batch",
            str(args.batch),
            "--window",
            str(args.window),
            "--codes",
            str(args.codes),
        ]
        out = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, check=True)
        results[name] = json.loads(out.stdout.strip().splitlines()[-1])
    j, t = results["jax"], results["torch"]
    sys.path.insert(0, str(REPO))
    from benchmarks._synth_common import machine

    print(f"machine: {machine()}")
    print(
        f"batch {args.batch} x {args.window} frames, K = {args.codes}, width 512; "
        f"torch threads {t['threads']}"
    )
    print("| figure | JAX (bmocap_jax) | PyTorch (same model) | ratio |")
    print("|---|---:|---:|---:|")
    print(
        f"| train step, median (s) | {j['step_s']:.3f} | {t['step_s']:.3f} | "
        f"{t['step_s'] / j['step_s']:.2f}x faster |"
    )
    flops = FLOPS_PER_STEP * (args.batch / 32) * (args.window / 64)
    print(
        f"| achieved GFLOP/s (PyTorch's FLOPs) | {flops / j['step_s'] / 1e9:.0f} | "
        f"{flops / t['step_s'] / 1e9:.0f} | |"
    )
    print(
        f"| tokenization (frames/s, 32 x 196) | {j['encode_frames_s']:,.0f} | "
        f"{t['encode_frames_s']:,.0f} | "
        f"{j['encode_frames_s'] / t['encode_frames_s']:.2f}x |"
    )
    for label, key in (("training (max RSS after the steps, MB)", "train_peak_rss_mb"),
                       ("whole run (tokenization included, MB)", "peak_rss_mb")):
        print(f"| peak memory, {label} | {j[key]:,.0f} | {t[key]:,.0f} | "
              f"{j[key] / t[key]:.2f}x |")


if __name__ == "__main__":
    main()
