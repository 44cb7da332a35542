"""Loss weighting for large codebooks (the paper: "a loss-weighting strategy to keep [the larger
codebook] stable and avoid collapse", no detail given): `loss.weighting` at K = 512, 2048, 8192,
real + synthetic 1:2.

    bmocap sweep experiments/sweeps/loss_weighting.py --data DATA --synthetic SYNTH \
        --workdir runs/weighting --eval-split test --eval-split ood

Members: 'reconstruction' with weights 1/1 (no weighting: T2M-GPT's loss on the mixed batch),
'balanced' (each source half of every term, reconstruction, commitment and EMA statistics) and
'latents' with synthetic weight 0.5 (synthetic latents count half in the commitment and the EMA
codebook update; the reconstruction is unweighted). Base: `cpu_small` at the demo's 1,200 steps;
its batch holds 32 x 16 = 512 latents, so K = 2048 and 8192 are 4x and 16x the latents per step
(the paper scale's K = 16384 and 65536 relative to its 4,096). Results: docs/tokenizer.md.
"""

from bmocap_jax.configs import tokenizer as tc

STEPS = 1200
SIZES = (512, 2048, 8192)
OPTIONS = (
    {"loss.weighting": "reconstruction"},
    {"loss.weighting": "balanced"},
    {"loss.weighting": "latents", "loss.synthetic_weight": 0.5},
)


def get_config():
    return tc.apply_overrides(
        tc.CPU_SMALL,
        [f"run.steps={STEPS}", f"run.checkpoint_every={STEPS}", "data.ratio=1:2"],
    )


# With the EMA at mu 0.99 a code's count settles at its hits per step, so a reset threshold t
# keeps at most (latents per step) / t codes alive: 512 / 0.125 = 4096 here, whatever K is.
# The last member lowers t in proportion to K to lift that cap at K 8192.
LOW_THRESHOLD = {"model.num_codes": 8192, "loss.weighting": "reconstruction",
                 "quantizer.reset_threshold": 0.125 * 512 / 8192}


def sweep():
    return [{"model.num_codes": k, **option} for k in SIZES for option in OPTIONS] + [
        LOW_THRESHOLD
    ]
