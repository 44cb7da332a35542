"""CPU-sized sweep on the embedded dataset: codebook size x mixing ratio.

    bmocap make-toy-data runs/toy --clips 280
    bmocap synth runs/toy runs/toy_syn --multiplier 4          # synthetic motion (issue 3)
    bmocap sweep experiments/sweeps/toy_ratio_codebook.py --data runs/toy --synthetic runs/toy_syn \
        --workdir runs/toy_sweep --eval-split test --eval-split ood

6 members x about 3 minutes on 2 CPU cores. Reports MPJPE on held-in test clips and on the
held-out families (ood), utilisation and perplexity per member, in runs/toy_sweep/results.md.
"""

from bmocap_jax.configs import tokenizer as tc


def get_config():
    return tc.CPU_SMALL


def sweep():
    return [
        {"model.num_codes": k, "data.ratio": r} for k in (256, 1024) for r in ("1:0", "1:1", "1:2")
    ]
