"""Tokenizer (VQ-VAE) configuration: model, quantizer, loss, optimiser, data and run fields.

`paper`: T2M-GPT's published VQ recipe with the paper's changes: width = code dim = 512,
K = 2048, depth 3, dilation growth 3, downsampling 4; AdamW 2e-4 (betas 0.9/0.99, no weight
decay), 1000 warm-up steps then x0.05 at step 200k (T2M-GPT's milestone; the paper states only
the total); batch 256 windows of 64 frames; smooth-L1 + 0.5 x ric + 0.02 x commitment;
500k iterations (the paper's ablation setting); real:synthetic 1:2 (the final model).
`cpu_small`: the same recipe at widths and steps that train on a 2-core CPU in minutes (width
128, depth 2, K 512, batch 32, 2000 steps, dead-code threshold scaled to the batch).
"""

from __future__ import annotations

import dataclasses

from bmocap_jax.configs.base import apply_overrides, from_dict, load_config, to_dict  # noqa: F401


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


@dataclasses.dataclass(frozen=True)
class QuantizerConfig:
    mu: float = 0.99
    reset_threshold: float = 1.0  # codes whose EMA count is below this are dead
    reset_every: int = 1  # steps between resets (T2M-GPT: every step)
    reset_source: str = "batch"  # 'batch': row k of the batch (T2M-GPT); 'random'
    reset_stats: bool = False  # T2M-GPT keeps a dead code's EMA statistics
    chunk_size: int = 4096  # codes per chunk of the distance computation


@dataclasses.dataclass(frozen=True)
class LossConfig:
    reconstruction: str = "l1_smooth"
    alpha: float = 0.5  # weight of the ric (joint position) term
    beta: float = 0.02  # commitment weight
    real_weight: float = 1.0  # per-window loss weight of real windows
    synthetic_weight: float = 1.0  # ... and of synthetic windows


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 2e-4
    b1: float = 0.9
    b2: float = 0.99
    weight_decay: float = 0.0
    warmup_steps: int = 1000
    milestones: tuple[int, ...] = (200_000,)
    gamma: float = 0.05


@dataclasses.dataclass(frozen=True)
class DataConfig:
    window: int = 64
    batch_size: int = 256
    ratio: str = "1:2"  # real:synthetic windows; '1:0' = real only
    split: str = "train"
    normalization: str = (
        "dataset"  # 'dataset': the real data's Mean/Std; 'evaluator': std/5 on root+contacts
    )
    synthetic_split: str = "all"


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


PAPER = TokenizerConfig()

CPU_SMALL = TokenizerConfig(
    model=ModelConfig(width=128, code_dim=128, num_codes=512, depth=2),
    # T2M-GPT's dead-code threshold (1 hit per batch of 256 x 16 latents) scaled to this batch
    # of 32 x 16: with 1.0 most codes would be reset at every step.
    quantizer=QuantizerConfig(reset_threshold=0.125),
    optim=OptimConfig(lr=1e-3, warmup_steps=100, milestones=(1_600,), gamma=0.2),
    data=DataConfig(batch_size=32, ratio="1:0"),
    run=RunConfig(steps=2_000, log_every=50, checkpoint_every=500),
)

PRESETS = {"paper": PAPER, "cpu_small": CPU_SMALL}


def get_config(name_or_path: str = "cpu_small", overrides=()) -> TokenizerConfig:
    return apply_overrides(load_config(name_or_path, PRESETS), list(overrides))


def config_from_dict(d: dict) -> TokenizerConfig:
    return from_dict(TokenizerConfig, d, "tokenizer config")
