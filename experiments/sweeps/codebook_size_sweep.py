"""Codebook-size ablation (the paper's appendix "Codebook Size Ablation", ratio 1:1).

    bmocap sweep experiments/sweeps/codebook_size_sweep.py --data HumanML3D --synthetic SYNTH \
        --workdir runs/codebook --eval-split test --eval-split ood

Paper scale (`paper` preset, 500k steps per member, K = 1024 ... 32768) needs a GPU: about a day
per member on one. On the embedded data use `--set run.steps=2000 --set model.width=128 ...` or
the `cpu_small` base below (about 10 minutes per member on 2 CPU cores).
Targets (paper, HumanML3D, reconstruction FID): best near K = 2048-4096; K = 2048 keeps ~76% of
codes active, K >= 4096 enters an under-used regime.
"""

from bmocap_jax.configs import tokenizer as tc

SIZES = (1024, 2048, 4096, 8192, 16384, 32768)


def get_config():
    return tc.apply_overrides(tc.PAPER, ["data.ratio=1:1"])


def sweep():
    return [{"model.num_codes": k} for k in SIZES]
