"""Generator (T2M-GPT transformer) training configuration and presets.

`paper`: T2M-GPT's README recipe (embed 1024, 9 + 9 layers, 16 heads, block 51, dropout 0.1,
batch 128, AdamW betas (0.5, 0.9), weight decay 1e-6, lr 1e-4, x0.05 at 150k, 300k steps,
pkeep 0.5). `cpu_small`: the same recipe at widths and steps a 2-core CPU trains in minutes.
"""

from __future__ import annotations

import dataclasses

from bmocap_jax.configs.base import (
    BELOW_ONE,
    COMPUTE_DTYPES,
    NON_NEGATIVE,
    NON_NEGATIVE_INT,
    POSITIVE_INT,
    Relation,
    Rule,
    apply_overrides,
    constraints,
    each,
    from_dict,
    load_config,
    one_of,
    register_kind,
)

# generator.steps.corrupt_inputs: a keep rate, or below 0 for one drawn per batch from U(0, 1)
PKEEP = Rule(lambda v: v == -1 or 0 <= v <= 1, "a probability in [0, 1], or -1 (drawn U(0, 1))")


@constraints(
    Relation(
        ("embed_dim", "n_head"), lambda e, h: e % h == 0, "{embed_dim} to be a multiple of {n_head}"
    ),
    num_codes=POSITIVE_INT, embed_dim=POSITIVE_INT, clip_dim=POSITIVE_INT,
    block_size=POSITIVE_INT, num_layers=POSITIVE_INT, n_head=POSITIVE_INT, fc_rate=POSITIVE_INT,
    dropout=BELOW_ONE, compute_dtype=one_of(*COMPUTE_DTYPES),
)
@dataclasses.dataclass(frozen=True)
class ModelConfig:
    num_codes: int = 512  # K of the tokenizer whose tokens the generator reads
    embed_dim: int = 1024
    clip_dim: int = 512
    block_size: int = 51
    num_layers: int = 9  # per half: the model has 2 x num_layers blocks
    n_head: int = 16
    fc_rate: int = 4
    dropout: float = 0.1
    # 'bfloat16': matmuls and activations in bf16; layer-norm statistics, the softmax, the
    # logits and the loss stay float32 (generator.gpt)
    compute_dtype: str = "float32"


@constraints(
    lr=NON_NEGATIVE, b1=BELOW_ONE, b2=BELOW_ONE, weight_decay=NON_NEGATIVE,
    milestones=each(NON_NEGATIVE_INT), gamma=NON_NEGATIVE,
)
@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-4
    b1: float = 0.5
    b2: float = 0.9
    weight_decay: float = 1e-6
    milestones: tuple[int, ...] = (150_000,)
    gamma: float = 0.05


@constraints(batch_size=POSITIVE_INT, pkeep=PKEEP)
@dataclasses.dataclass(frozen=True)
class DataConfig:
    batch_size: int = 128
    pkeep: float = 0.5  # share of input tokens kept; the rest become random codes (-1: U(0, 1))


@constraints(token_rows=one_of("keep", "reinit"))
@dataclasses.dataclass(frozen=True)
class InitConfig:
    # How a pretrained generator's token rows are used when the tokenizer's K differs (or when
    # its codes mean something else): 'keep' copies code rows 0..min(K_old, K_new) - 1,
    # 'reinit' draws every code row afresh; END and PAD always move to K and K + 1.
    token_rows: str = "reinit"


@constraints(
    steps=POSITIVE_INT, log_every=POSITIVE_INT, checkpoint_every=POSITIVE_INT,
    eval_every=NON_NEGATIVE_INT, seed=NON_NEGATIVE_INT, devices=NON_NEGATIVE_INT,
)
@dataclasses.dataclass(frozen=True)
class RunConfig:
    steps: int = 300_000
    log_every: int = 100
    checkpoint_every: int = 10_000
    eval_every: int = 10_000  # validation (when given) every this many steps and at the end
    seed: int = 123
    devices: int = 0  # 0: all available devices on the data mesh


@dataclasses.dataclass(frozen=True)
class GeneratorConfig:
    model: ModelConfig = ModelConfig()
    optim: OptimConfig = OptimConfig()
    data: DataConfig = DataConfig()
    init: InitConfig = InitConfig()
    run: RunConfig = RunConfig()


register_kind("generator", GeneratorConfig)

PAPER = GeneratorConfig()

CPU_SMALL = GeneratorConfig(
    model=ModelConfig(embed_dim=128, num_layers=2, n_head=4),
    optim=OptimConfig(lr=5e-4, milestones=(1_500,), gamma=0.2),
    data=DataConfig(batch_size=32),
    run=RunConfig(steps=2_000, log_every=50, checkpoint_every=500, eval_every=500),
)

PRESETS = {"paper": PAPER, "cpu_small": CPU_SMALL}


def get_config(name_or_path: str = "cpu_small", overrides=()) -> GeneratorConfig:
    return apply_overrides(load_config(name_or_path, PRESETS), list(overrides))


def config_from_dict(d: dict) -> GeneratorConfig:
    return from_dict(GeneratorConfig, d, "generator config")
