"""Configuration of the text-motion evaluator (model sizes, training recipe) with the `paper`
and `cpu_small` presets (docs/evaluation.md#the-evaluator-configuration-configsevaluatorpy)."""

from __future__ import annotations

import dataclasses

from bmocap_jax.configs.base import (
    BELOW_ONE,
    NON_EMPTY,
    NON_NEGATIVE,
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    Relation,
    apply_overrides,
    at_least,
    constraints,
    from_dict,
    load_config,
    one_of,
    register_kind,
    to_dict,
)

__all__ = [
    "EvaluatorModelConfig",
    "EvaluatorTrainConfig",
    "PAPER",
    "CPU_SMALL",
    "PRESETS",
    "get_config",
    "apply_overrides",
    "to_dict",
    "model_config_from_dict",
    "train_config_from_dict",
]


@constraints(
    dim_pose=at_least(5), dim_word=POSITIVE_INT, dim_pos_ohot=POSITIVE_INT,
    dim_movement_enc_hidden=POSITIVE_INT, dim_movement_latent=POSITIVE_INT,
    dim_text_hidden=POSITIVE_INT, dim_motion_hidden=POSITIVE_INT, dim_coemb_hidden=POSITIVE_INT,
    unit_length=POSITIVE_INT,
)
@dataclasses.dataclass(frozen=True)
class EvaluatorModelConfig:
    """Sizes of the three evaluator networks (official values by default)."""

    dim_pose: int = 263  # motion features; the movement encoder reads dim_pose - 4
    dim_word: int = 300  # word vector size (GloVe 300)
    dim_pos_ohot: int = 15  # POS classes
    dim_movement_enc_hidden: int = 512
    dim_movement_latent: int = 512
    dim_text_hidden: int = 512
    dim_motion_hidden: int = 1024
    dim_coemb_hidden: int = 512
    unit_length: int = 4  # frames per movement step (two stride-2 convolutions)


@constraints(
    Relation(
        ("min_motion_len", "max_motion_len"), lambda a, b: a < b,
        "{min_motion_len} < {max_motion_len}",
    ),
    text=one_of("glove", "vocab"), min_word_count=NON_NEGATIVE_INT, max_text_len=POSITIVE_INT,
    min_motion_len=POSITIVE_INT, max_motion_len=POSITIVE_INT, max_motion_length=POSITIVE_INT,
    feat_bias=POSITIVE, split=NON_EMPTY, val_split=NON_EMPTY,
    movement_steps=NON_NEGATIVE_INT, movement_batch_size=POSITIVE_INT,
    movement_window=POSITIVE_INT, movement_lr=NON_NEGATIVE, lambda_sparsity=NON_NEGATIVE,
    lambda_smooth=NON_NEGATIVE, movement_dropout=BELOW_ONE, steps=NON_NEGATIVE_INT,
    batch_size=POSITIVE_INT, lr=NON_NEGATIVE, margin=NON_NEGATIVE, grad_clip=POSITIVE,
    log_every=POSITIVE_INT, eval_every=NON_NEGATIVE_INT, save_every=POSITIVE_INT,
    eval_batches=NON_NEGATIVE_INT,
)
@dataclasses.dataclass(frozen=True)
class EvaluatorTrainConfig:
    """Training recipe: movement auto-encoder stage, then the contrastive co-embedding stage."""

    model: EvaluatorModelConfig = EvaluatorModelConfig()
    # Text side: "glove" = fixed vectors from glove_dir (our_vab_*), "vocab" = a vocabulary built
    # from the training captions with a word embedding learned together with the text encoder.
    text: str = "glove"
    glove_dir: str = ""
    min_word_count: int = 1
    max_text_len: int = 20
    # Data protocol (as the evaluation dataset).
    min_motion_len: int = 40
    max_motion_len: int = 200  # exclusive
    max_motion_length: int = 196  # padded length
    feat_bias: float = 5.0  # root and foot-contact std divided by this (evaluator's meta stats)
    split: str = "train"
    val_split: str = "val"
    # Stage 1: movement encoder/decoder auto-encoder (L1 + sparsity + smoothness on the latents).
    movement_steps: int = 20000
    movement_batch_size: int = 128
    movement_window: int = 24  # frames per training window (multiple of unit_length)
    movement_lr: float = 1e-4
    lambda_sparsity: float = 0.001
    lambda_smooth: float = 0.001
    movement_dropout: float = 0.2
    # Stage 2: text and motion encoders on the frozen movement encoder.
    steps: int = 100000
    batch_size: int = 8
    lr: float = 1e-4
    margin: float = 10.0
    grad_clip: float = 0.5  # per encoder, as the reference clips each network separately
    # Bookkeeping.
    log_every: int = 50
    eval_every: int = 1000
    save_every: int = 1000
    eval_batches: int = 8  # validation batches of 32 for the logged val loss / R-precision


register_kind("evaluator", EvaluatorTrainConfig)

PAPER = EvaluatorTrainConfig()

CPU_SMALL = EvaluatorTrainConfig(
    model=EvaluatorModelConfig(
        dim_word=64,
        dim_movement_enc_hidden=128,
        dim_movement_latent=128,
        dim_text_hidden=128,
        dim_motion_hidden=128,
        dim_coemb_hidden=128,
    ),
    text="vocab",
    batch_size=32,
    movement_steps=400,
    movement_batch_size=64,
    steps=1500,
    lr=1e-3,
    movement_lr=1e-3,
    log_every=25,
    eval_every=250,
    save_every=250,
    eval_batches=4,
)

PRESETS = {"paper": PAPER, "cpu_small": CPU_SMALL}


def get_config(name_or_path: str) -> EvaluatorTrainConfig:
    """A preset (`paper`, `cpu_small`) or `get_config()` of an experiment .py file."""
    return load_config(name_or_path, PRESETS)


def model_config_from_dict(d: dict) -> EvaluatorModelConfig:
    return from_dict(EvaluatorModelConfig, d, "evaluator model config")


def train_config_from_dict(d: dict) -> EvaluatorTrainConfig:
    return from_dict(EvaluatorTrainConfig, d, "evaluator config")
