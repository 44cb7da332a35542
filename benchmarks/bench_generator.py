"""Generator speed and memory: the JAX text-to-motion transformer's train step vs PyTorch, and the
cached (key/value) sampler vs a naive sampler that recomputes the whole prefix at every step.

    python benchmarks/bench_generator.py [--iters 3] [--batch 8] [--quick]

1. Train step at the `paper` widths (configs.generator.PAPER.model: embed 1024, 9 + 9 layers,
   16 heads, block 51, K 512; 228 M parameters) on one random batch of `--batch` x 51 tokens
   (END = K at each row's length, PAD = K + 1 after it): corruption (pkeep 0.5), forward with
   dropout, the per-sample mean cross-entropy over the tokens and END
   (generator.steps.sequence_loss), backward and AdamW (1e-4, betas 0.5/0.9, weight decay 1e-6).
   JAX: what `bmocap generator train` runs, stages.generator.compiled_step (compiled before the
   state exists) on stages.generator.fresh_state. PyTorch: the
   torch transformer written for the parity tests (tests/torch_reference/t2mgpt.py), the same
   loss and torch.optim.AdamW, with as many intra-op threads as this process may use. Each runs
   in its own process, so its peak memory (max RSS) is its own.
2. Greedy sampling of `--sample-batch` sequences of `--sample-tokens` tokens at a smaller width
   (default embed 512, 4 + 4 layers, 8 heads, K 512), END masked to -inf so every row runs full
   length: the cached sampler (generator.sampling.sample over transformer_step_fn, the loop and
   cache behind Generator.sample / sample_transformer) against a Python loop over
   generator.gpt.logits on all tokens so far (one compile per prefix length; compiled in a
   warm-up run that is not timed). Both must pick the same tokens.

Prints the machine and one Markdown table. Runtime with the defaults: about 2.5 minutes on a quiet
2-core machine, 4 when other work shares it (--quick: tiny sizes, 40 s, mostly compiles).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks._synth_common import cores, machine, table  # noqa: E402
from benchmarks.bench_tokenizer import _median_time  # noqa: E402

# --quick: tiny sizes for both parts (seconds).
QUICK_TRAIN = {"embed_dim": 64, "num_layers": 1, "n_head": 4, "num_codes": 64}
QUICK_SAMPLE = {"embed_dim": 64, "num_layers": 1, "n_head": 4, "num_codes": 64}


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def train_sizes(args) -> dict:
    from bmocap_jax.configs import generator as gc

    m = gc.PAPER.model
    sizes = {
        "num_codes": m.num_codes,
        "embed_dim": m.embed_dim,
        "clip_dim": m.clip_dim,
        "block_size": m.block_size,
        "num_layers": m.num_layers,
        "n_head": m.n_head,
        "fc_rate": m.fc_rate,
        "dropout": m.dropout,
    }
    return {**sizes, **(QUICK_TRAIN if args.quick else {})}


def train_flops(s: dict, batch: int) -> float:
    """Matmul FLOPs of forward + backward (3 x forward) for a batch of `batch` x block tokens."""
    e, t, blocks = s["embed_dim"], s["block_size"], 2 * s["num_layers"]
    dense = blocks * (4 * e * e + 2 * s["fc_rate"] * e * e) + e * (s["num_codes"] + 1)
    fwd = 2 * batch * t * dense + blocks * 2 * 2 * batch * t * t * e  # + q k^T and att v
    return 3.0 * fwd


def random_batch(s: dict, batch: int, seed: int = 0) -> dict:
    """text_feature (B, clip_dim), tokens (B, block) with END at `length` and PAD after, length."""
    import numpy as np

    rng = np.random.default_rng(seed)
    k, t = s["num_codes"], s["block_size"]
    length = rng.integers(t // 2, t, batch).astype(np.int32)  # END at length <= block - 1
    tokens = rng.integers(0, k, (batch, t)).astype(np.int32)
    pos = np.arange(t)[None, :]
    tokens = np.where(pos == length[:, None], k, tokens)
    tokens = np.where(pos > length[:, None], k + 1, tokens).astype(np.int32)
    clip = rng.standard_normal((batch, s["clip_dim"])).astype(np.float32)
    return {"text_feature": clip, "tokens": tokens, "length": length}


def _timed_steps(run_step, iters: int, warmup: int) -> tuple[float, float]:
    """(first call's seconds, median seconds of `iters` calls after `warmup` more)."""
    t = time.perf_counter()
    run_step()
    first = time.perf_counter() - t
    return first, _median_time(run_step, iters, warmup=warmup)


def worker_jax(args) -> dict:
    import dataclasses

    import jax

    from bmocap_jax.configs import generator as gc
    from bmocap_jax.infra import loop, sharding
    from bmocap_jax.infra.state import count_params
    from bmocap_jax.stages import generator as driver

    # what `bmocap generator train` runs: the step compiled before the state exists
    s = train_sizes(args)
    cfg = dataclasses.replace(gc.PAPER, model=gc.ModelConfig(**s),
                              data=dataclasses.replace(gc.PAPER.data, batch_size=args.batch))
    mesh = sharding.make_mesh(1)
    t0 = time.perf_counter()
    step = driver.compiled_step(cfg, mesh)
    compile_s = time.perf_counter() - t0
    state = loop.state_ready(sharding.put_replicated(driver.fresh_state(cfg), mesh))
    n_params = count_params(state.params)
    batch = sharding.put_batch(random_batch(s, args.batch), mesh)
    holder = {"state": state}
    losses = []

    def run_step():
        holder["state"], metrics = step(holder["state"], batch)
        losses.append(float(jax.block_until_ready(metrics["loss"])))

    first, med = _timed_steps(run_step, args.iters, args.warmup)
    return {
        "first_s": compile_s + first,  # compiled ahead, then the first step
        "step_s": med,
        "params": n_params,
        "loss0": losses[0],
        "device": str(jax.devices()[0]),
        "peak_rss_mb": peak_rss_mb(),
    }


def worker_torch(args) -> dict:
    import torch
    import torch.nn.functional as F

    from bmocap_jax.configs import generator as gc
    from tests.torch_reference import t2mgpt as ref

    torch.set_num_threads(cores())
    torch.manual_seed(0)
    s = train_sizes(args)
    model = ref.Text2MotionTransformer(
        num_codes=s["num_codes"],
        embed_dim=s["embed_dim"],
        clip_dim=s["clip_dim"],
        block_size=s["block_size"],
        num_layers=s["num_layers"],
        n_head=s["n_head"],
        dropout=s["dropout"],
        fc_rate=s["fc_rate"],
    )
    o = gc.PAPER.optim
    opt = torch.optim.AdamW(
        model.parameters(), lr=o.lr, betas=(o.b1, o.b2), weight_decay=o.weight_decay
    )
    b = {k: torch.from_numpy(v) for k, v in random_batch(s, args.batch).items()}
    tokens, length, clip = b["tokens"].long(), b["length"].long(), b["text_feature"]
    k, pkeep = s["num_codes"], gc.PAPER.data.pkeep
    valid = torch.arange(tokens.shape[1])[None, :] <= length[:, None]
    labels = tokens.clamp(max=k)  # PAD has no logit; masked out below
    losses = []

    def run_step():
        model.train()
        inputs = tokens[:, :-1]
        keep = torch.bernoulli(torch.full(inputs.shape, pkeep)).bool()
        inputs = torch.where(keep, inputs, torch.randint_like(inputs, k))
        logits = model(inputs, clip)  # (B, block, K + 1)
        ce = F.cross_entropy(logits.transpose(1, 2), labels, reduction="none")
        loss = ((ce * valid).sum(1) / valid.sum(1).clamp(min=1)).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))

    first, med = _timed_steps(run_step, args.iters, args.warmup)
    n_params = sum(p.numel() for p in model.parameters())
    return {
        "first_s": first,
        "step_s": med,
        "params": n_params,
        "loss0": losses[0],
        "threads": torch.get_num_threads(),
        "peak_rss_mb": peak_rss_mb(),
    }


def worker_sample(args) -> dict:
    from functools import partial

    import jax
    import jax.numpy as jnp
    import numpy as np

    from bmocap_jax.generator import gpt, sampling

    sizes = {
        "num_codes": args.sample_codes,
        "embed_dim": args.sample_embed,
        "num_layers": args.sample_layers,
        "n_head": args.sample_heads,
    }
    if args.quick:
        sizes.update(QUICK_SAMPLE)
    n, b = args.sample_tokens, args.sample_batch
    cfg = gpt.GPTConfig(**sizes, block_size=n + 1)
    model = gpt.build_model(cfg)
    params = gpt.init_params(model, jax.random.key(0))
    clip = jax.random.normal(jax.random.key(1), (b, cfg.clip_dim))
    end = cfg.end_token

    @partial(jax.jit, static_argnames=("model",))
    def cached(params, clip, model):
        base = sampling.transformer_step_fn(model, params, clip)

        def step(cache, prev, position):  # the library step with END masked out
            logits, cache = base(cache, prev, position)
            return logits.at[:, end].set(-jnp.inf), cache

        return sampling.sample(
            step,
            gpt.init_cache(model, clip.shape[0]),
            clip.shape[0],
            max_tokens=model.block_size - 1,
            end_token=end,
            pad_token=end + 1,
            greedy=True,
            empty="keep",
        )

    def naive(params, clip, model):
        idx = jnp.zeros((clip.shape[0], 0), jnp.int32)
        for _ in range(model.block_size - 1):
            logits = gpt.logits(params, clip, idx, model)[:, -1]
            logits = logits.at[:, end].set(-jnp.inf)
            idx = jnp.concatenate([idx, jnp.argmax(logits, -1).astype(jnp.int32)[:, None]], 1)
        return idx

    out = {}

    def run_cached():
        out["cached"] = jax.block_until_ready(cached(params, clip, model))

    def run_naive():
        out["naive"] = jax.block_until_ready(naive(params, clip, model))

    first_c, t_c = _timed_steps(run_cached, args.sample_iters, 1)
    first_n, t_n = _timed_steps(run_naive, args.sample_iters, 0)
    tok_c, len_c = (np.asarray(x) for x in out["cached"])
    tok_n = np.asarray(out["naive"])
    return {
        "cached_s": t_c,
        "naive_s": t_n,
        "cached_first_s": first_c,
        "naive_first_s": first_n,
        "same": bool(np.array_equal(tok_c, tok_n)),
        "full_length": bool(np.all(len_c == n)),
        "match_share": float(np.mean(tok_c == tok_n)),
        "params": sum(x.size for x in jax.tree.leaves(params)),
        "sizes": sizes,
        "peak_rss_mb": peak_rss_mb(),
    }


WORKERS = {"jax": worker_jax, "torch": worker_torch, "sample": worker_sample}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iters", type=int, default=3, help="timed train steps per framework")
    parser.add_argument(
        "--warmup", type=int, default=0, help="untimed steps after the first (which is never timed)"
    )
    parser.add_argument("--batch", type=int, default=8, help="train batch (x 51 tokens)")
    parser.add_argument("--sample-batch", type=int, default=16)
    parser.add_argument("--sample-tokens", type=int, default=50)
    parser.add_argument("--sample-embed", type=int, default=512)
    parser.add_argument("--sample-layers", type=int, default=4, help="per half")
    parser.add_argument("--sample-heads", type=int, default=8)
    parser.add_argument("--sample-codes", type=int, default=512)
    parser.add_argument("--sample-iters", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="tiny sizes (seconds)")
    parser.add_argument("--worker", choices=tuple(WORKERS), default=None)
    args = parser.parse_args()
    if args.quick:  # smaller defaults; flags given explicitly still win
        parser.set_defaults(iters=2, batch=4, sample_batch=4, sample_tokens=10, sample_iters=2)
        args = parser.parse_args()
    if args.worker is not None:
        print(json.dumps(WORKERS[args.worker](args)))
        return

    forwarded = sys.argv[1:]
    load_start = os.getloadavg()[0]
    results = {}
    for name in ("jax", "torch", "sample"):
        cmd = [sys.executable, __file__, "--worker", name, *forwarded]
        out = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
        if out.returncode:
            sys.exit(f"{name} worker failed:\n{out.stderr[-4000:]}")
        results[name] = json.loads(out.stdout.strip().splitlines()[-1])
    j, t, smp = results["jax"], results["torch"], results["sample"]

    s = train_sizes(args)
    flops = train_flops(s, args.batch)
    nb, nt = args.sample_batch, args.sample_tokens
    ss = smp["sizes"]
    width = "paper widths" if not args.quick else "quick widths"
    print(
        f"machine: {machine()}; JAX {j['device']}, torch threads {t['threads']}; "
        f"1-min load average {load_start:.1f} at start, {os.getloadavg()[0]:.1f} at end"
    )
    print(
        f"train: {width} (embed {s['embed_dim']}, {s['num_layers']} + {s['num_layers']} layers, "
        f"{s['n_head']} heads, block {s['block_size']}, K {s['num_codes']}; "
        f"{j['params']:,} JAX / {t['params']:,} torch parameters, the latter with the unused "
        f"pos_embedding and the frozen sinusoid), batch {args.batch} x "
        f"{s['block_size']} tokens, {args.iters} timed steps after {1 + args.warmup} warm-up; "
        f"first loss JAX {j['loss0']:.3f}, torch {t['loss0']:.3f}"
    )
    print(
        f"sampling: embed {ss['embed_dim']}, {ss['num_layers']} + {ss['num_layers']} layers, "
        f"{ss['n_head']} heads, K {ss['num_codes']} ({smp['params']:,} parameters), batch {nb} "
        f"x {nt} tokens, greedy, END masked; median of {args.sample_iters} runs"
    )
    rate = lambda sec: nb / sec  # noqa: E731
    rows = [
        (
            "train step, median s (JAX vs PyTorch)",
            f"{j['step_s']:.3f}",
            f"{t['step_s']:.3f}",
            f"{t['step_s'] / j['step_s']:.2f}x",
        ),
        (
            "train step, first call s (JAX incl. compile vs PyTorch)",
            f"{j['first_s']:.2f}",
            f"{t['first_s']:.2f}",
            "",
        ),
        (
            "train, achieved GFLOP/s (matmuls; JAX vs PyTorch)",
            f"{flops / j['step_s'] / 1e9:.0f}",
            f"{flops / t['step_s'] / 1e9:.0f}",
            "",
        ),
        (
            "train, peak memory MB (max RSS; JAX vs PyTorch)",
            f"{j['peak_rss_mb']:,.0f}",
            f"{t['peak_rss_mb']:,.0f}",
            f"{t['peak_rss_mb'] / j['peak_rss_mb']:.2f}x",
        ),
        (
            "sampling, sequences/s (cached KV vs naive recompute)",
            f"{rate(smp['cached_s']):,.2f}",
            f"{rate(smp['naive_s']):,.2f}",
            f"{smp['naive_s'] / smp['cached_s']:.1f}x",
        ),
        (
            "sampling, tokens/s (cached KV vs naive recompute)",
            f"{nb * nt / smp['cached_s']:,.0f}",
            f"{nb * nt / smp['naive_s']:,.0f}",
            "",
        ),
        (
            "sampling, first call s (incl. compile; cached vs naive)",
            f"{smp['cached_first_s']:.2f}",
            f"{smp['naive_first_s']:.2f}",
            "",
        ),
    ]
    print()
    print(
        table(
            rows,
            (
                "figure (ours vs baseline)",
                "ours",
                "baseline",
                "ratio (baseline / ours; >1: ours faster or smaller)",
            ),
        )
    )
    print()
    print(
        f"same tokens: {'yes' if smp['same'] else 'no'}"
        + ("" if smp["same"] else f" ({smp['match_share']:.1%} of positions agree)")
        + f"; all rows full length: {'yes' if smp['full_length'] else 'no'}"
    )


if __name__ == "__main__":
    main()
