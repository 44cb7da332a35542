"""Tokenizer (VQ-VAE) configuration: model, quantizer, loss, optimiser, data and run fields.

`paper`: T2M-GPT's published VQ recipe with the paper's changes: width = code dim = 512,
K = 2048, depth 3, dilation growth 3, downsampling 4; AdamW 2e-4 (betas 0.9/0.99, no weight
decay); batch 256 windows of 64 frames; smooth-L1 + 0.5 x ric + 0.02 x commitment; T2M-GPT's
normalisation (its meta mean/std, or the same rule applied to the dataset's Mean/Std: root and
foot-contact std / 5); 500k iterations (the paper's ablation setting); real:synthetic 1:2 (the
final model). The schedule: 1000 warm-up steps inside the 500k, then x0.05 at 2/3 of the run.
The paper states only the total; 2/3 is T2M-GPT's proportion (its milestone 200k of 300k
iterations, warm-up counted outside them). T2M-GPT's own reading stays available:
`--set optim.milestone_fractions=[] --set optim.milestones=[200000]` (with run.steps=300999
for its warm-up + 300k); keeping milestone 200k in a 500k run would leave 300k steps at 1e-5.
`cpu_small`: the same recipe at widths and steps that train on a 2-core CPU in minutes (width
128, depth 2, K 512, batch 32, 2000 steps, dead-code threshold scaled to the batch).
"""

from __future__ import annotations

import dataclasses

from bmocap_jax.configs.base import (
    BELOW_ONE,
    COMPUTE_DTYPES,
    NON_EMPTY,
    NON_NEGATIVE,
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    PROBABILITY,
    Rule,
    apply_overrides,
    constraints,
    each,
    from_dict,
    load_config,
    one_of,
    register_kind,
    to_dict,  # noqa: F401
)

# tokenizer.encdec.ACTIVATIONS, tokenizer.losses.RECONSTRUCTION, .WEIGHTINGS (a test keeps
# them equal)
ACTIVATIONS = ("relu", "silu", "gelu")
RECONSTRUCTIONS = ("l1_smooth", "l2", "l1")
WEIGHTINGS = ("reconstruction", "all", "latents", "balanced")
FRACTION = Rule(lambda v: 0 < v <= 1, "a fraction in (0, 1]")


def _is_ratio(text: str) -> bool:
    """'REAL:SYNTHETIC' with non-negative integer parts, not both zero (data.pipelines)."""
    parts = text.split(":")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        return False
    return int(parts[0]) + int(parts[1]) > 0


RATIO = Rule(_is_ratio, "REAL:SYNTHETIC with non-negative integers, not both 0 (e.g. 1:2)")


@constraints(
    input_dim=POSITIVE_INT, width=POSITIVE_INT, code_dim=POSITIVE_INT, num_codes=POSITIVE_INT,
    down_t=NON_NEGATIVE_INT, stride_t=POSITIVE_INT, depth=POSITIVE_INT,
    dilation_growth=POSITIVE_INT, activation=one_of(*ACTIVATIONS),
    compute_dtype=one_of(*COMPUTE_DTYPES),
)
@dataclasses.dataclass(frozen=True)
class ModelConfig:
    input_dim: int = 263
    width: int = 512
    code_dim: int = 512
    num_codes: int = 2048
    down_t: int = 2
    stride_t: int = 2
    depth: int = 3
    dilation_growth: int = 3
    activation: str = "relu"
    # 'bfloat16': convolutions in bf16 (a GPU's fast path); the nearest-code search, the EMA
    # statistics and the loss stay float32, and so do params and optimizer state
    compute_dtype: str = "float32"


@constraints(
    mu=PROBABILITY, reset_threshold=NON_NEGATIVE, reset_every=POSITIVE_INT,
    reset_source=one_of("batch", "random"), chunk_size=POSITIVE_INT,
)
@dataclasses.dataclass(frozen=True)
class QuantizerConfig:
    mu: float = 0.99
    reset_threshold: float = 1.0  # codes whose EMA count is below this are dead
    reset_every: int = 1  # steps between resets (T2M-GPT: every step)
    reset_source: str = "batch"  # 'batch': row k of the batch (T2M-GPT); 'random'
    reset_stats: bool = False  # T2M-GPT keeps a dead code's EMA statistics
    chunk_size: int = 4096  # codes per chunk of the distance computation


@constraints(
    reconstruction=one_of(*RECONSTRUCTIONS), alpha=NON_NEGATIVE, beta=NON_NEGATIVE,
    real_weight=NON_NEGATIVE, synthetic_weight=NON_NEGATIVE, weighting=one_of(*WEIGHTINGS),
)
@dataclasses.dataclass(frozen=True)
class LossConfig:
    reconstruction: str = "l1_smooth"
    alpha: float = 0.5  # weight of the ric (joint position) term
    beta: float = 0.02  # commitment weight
    real_weight: float = 1.0  # per-window weight of real windows
    synthetic_weight: float = 1.0  # ... and of synthetic windows
    # which terms the source weights reach (tokenizer.losses.source_weights): 'reconstruction'
    # (the recon + ric terms), 'all' (also commitment and EMA), 'latents' (commitment and EMA
    # only), 'balanced' (each source half of every term, whatever the ratio; ignores the weights)
    weighting: str = "reconstruction"


@constraints(
    lr=NON_NEGATIVE, b1=BELOW_ONE, b2=BELOW_ONE, weight_decay=NON_NEGATIVE,
    warmup_steps=NON_NEGATIVE_INT, milestones=each(NON_NEGATIVE_INT), gamma=NON_NEGATIVE,
    milestone_fractions=each(FRACTION),
)
@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 2e-4
    b1: float = 0.9
    b2: float = 0.99
    weight_decay: float = 0.0
    warmup_steps: int = 1000
    # lr x gamma at each milestone: fractions of run.steps (the paper-faithful reading) plus any
    # absolute steps (T2M-GPT's reading: milestones=[200000] in its 300k-step run)
    milestone_fractions: tuple[float, ...] = (2 / 3,)
    milestones: tuple[int, ...] = ()
    gamma: float = 0.05


@constraints(
    window=POSITIVE_INT, batch_size=POSITIVE_INT, ratio=RATIO, split=NON_EMPTY,
    normalization=one_of("dataset", "evaluator"), synthetic_split=NON_EMPTY,
    feat_bias=POSITIVE,
)
@dataclasses.dataclass(frozen=True)
class DataConfig:
    window: int = 64
    batch_size: int = 256
    ratio: str = "1:2"  # real:synthetic windows; '1:0' = real only
    split: str = "train"
    # 'evaluator' (T2M-GPT): the meta mean/std when `meta` names a folder, else the real data's
    # Mean/Std with the root [0:4] and foot-contact [259:263] std divided by feat_bias;
    # 'dataset': the real data's Mean/Std as they are
    normalization: str = "evaluator"
    meta: str = ""  # a folder with T2M-GPT's meta mean.npy/std.npy ('' = derive them)
    feat_bias: float = 5.0
    synthetic_split: str = "all"


@constraints(
    steps=POSITIVE_INT, log_every=POSITIVE_INT, checkpoint_every=POSITIVE_INT,
    eval_every=NON_NEGATIVE_INT, seed=NON_NEGATIVE_INT, devices=NON_NEGATIVE_INT,
)
@dataclasses.dataclass(frozen=True)
class RunConfig:
    steps: int = 500_000
    log_every: int = 100
    checkpoint_every: int = 5_000
    eval_every: int = 0  # 0: no in-training evaluation
    seed: int = 123
    devices: int = 0  # 0: all available devices on the data mesh


@dataclasses.dataclass(frozen=True)
class TokenizerConfig:
    model: ModelConfig = ModelConfig()
    quantizer: QuantizerConfig = QuantizerConfig()
    loss: LossConfig = LossConfig()
    optim: OptimConfig = OptimConfig()
    data: DataConfig = DataConfig()
    run: RunConfig = RunConfig()


register_kind("tokenizer", TokenizerConfig)

PAPER = TokenizerConfig()

CPU_SMALL = TokenizerConfig(
    model=ModelConfig(width=128, code_dim=128, num_codes=512, depth=2),
    # T2M-GPT's dead-code threshold (1 hit per batch of 256 x 16 latents) scaled to this batch
    # of 32 x 16: with 1.0 most codes would be reset at every step.
    quantizer=QuantizerConfig(reset_threshold=0.125),
    optim=OptimConfig(lr=1e-3, warmup_steps=100, milestone_fractions=(0.8,), gamma=0.2),
    data=DataConfig(batch_size=32, ratio="1:0"),
    run=RunConfig(steps=2_000, log_every=50, checkpoint_every=500),
)

PRESETS = {"paper": PAPER, "cpu_small": CPU_SMALL}


def get_config(name_or_path: str = "cpu_small", overrides=()) -> TokenizerConfig:
    return apply_overrides(load_config(name_or_path, PRESETS), list(overrides))


def config_from_dict(d: dict) -> TokenizerConfig:
    return from_dict(TokenizerConfig, d, "tokenizer config")
