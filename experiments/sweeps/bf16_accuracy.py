"""bfloat16 compute against float32 for the tokenizer: the same `cpu_small` run (same seed, same
data, same initial params) with `model.compute_dtype` float32 and bfloat16, real data only.

    bmocap make-toy-data data/toy
    bmocap sweep experiments/sweeps/bf16_accuracy.py --data data/toy --workdir runs/bf16 \
        --eval-split test --eval-split ood

Members: the compute dtype of the encoder and decoder convolutions, at the preset's seed and at
a second seed (the float32 spread between seeds is what a bf16 difference must be compared
with); in both dtypes, params, AdamW state, the EMA codebook, the nearest-code search and the
loss are float32. The table
(`results.md`) gives each member's final training loss and reconstruction errors (mm) side by
side. On a CPU bf16 runs at about float32's speed (this run checks accuracy, not speed:
benchmarks/bench_gpu.py times both on a GPU). Base: `cpu_small` cut to 600 steps (1-2
minutes per member on 2 CPU cores), milestone at 80%. Results: docs/tokenizer.md#mixed-precision.
"""

from bmocap_jax.configs import tokenizer as tc

STEPS = 600
DTYPES = ("float32", "bfloat16")
SECOND_SEED = 124  # a second pair: the float32-to-float32 spread between seeds is the yardstick


def get_config():
    return tc.apply_overrides(
        tc.CPU_SMALL, [f"run.steps={STEPS}", f"run.checkpoint_every={STEPS}", "data.ratio=1:0"]
    )


def sweep():
    return [{"model.compute_dtype": dtype} for dtype in DTYPES] + [
        {"model.compute_dtype": dtype, "run.seed": SECOND_SEED} for dtype in DTYPES
    ]
