"""Real:synthetic mixing-ratio ablation (the paper's appendix "Mixing Ratio Ablation", K = 2048).

    bmocap sweep experiments/sweeps/mixing_ratio_sweep.py --data HumanML3D --synthetic SYNTH \
        --workdir runs/ratio --eval-split test --eval-split ood

Members 1:0 (real only), 1:1, 1:2 (the paper's final model), 1:4. Paper scale needs a GPU
(500k steps each). Targets (paper): synthetic data lowers OOD MPJPE on Motion-X++ (1:2 best
overall, 252.4 mm vs 272.5 mm for T2M-GPT) while in-distribution reconstruction also improves.
"""

from bmocap_jax.configs import tokenizer as tc

RATIOS = ("1:0", "1:1", "1:2", "1:4")


def get_config():
    return tc.PAPER


def sweep():
    return [{"data.ratio": r} for r in RATIOS]
