"""Normalisation ablation of the tokenizer: the dataset's Mean/Std against T2M-GPT's
evaluator-scaled statistics (root and foot-contact std / 5), real only and real + synthetic 1:2.

    bmocap sweep experiments/sweeps/tokenizer_normalization.py --data DATA --synthetic SYNTH \
        --workdir runs/normalization --eval-split test --eval-split ood

Base: `cpu_small` at the demo's 1,200 steps (a few minutes per member on 2 CPU cores). The
paper does not ablate this; T2M-GPT trains with the evaluator-scaled statistics.
"""

from bmocap_jax.configs import tokenizer as tc

STEPS = 1200


def get_config():
    return tc.apply_overrides(
        tc.CPU_SMALL, [f"run.steps={STEPS}", f"run.checkpoint_every={STEPS}",
                       f"optim.milestones=[{int(STEPS * 0.8)}]"]
    )


def sweep():
    return [
        {"data.normalization": norm, "data.ratio": ratio}
        for ratio in ("1:0", "1:2")
        for norm in ("dataset", "evaluator")
    ]
