"""Trajectory-recovery configuration: model, loss, optimiser, data and run fields, with the
presets `paper` (the paper gives no numbers: every one is our choice) and `cpu_small`.
See docs/trajectory.md#configs.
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
    Relation,
    apply_overrides,
    constraints,
    each,
    from_dict,
    load_config,
    one_of,
    register_kind,
    to_dict,  # noqa: F401
)

# synthesis.trajectory.BODY_GROUPS (a test keeps them equal)
BODY_GROUPS = ("ric", "rot6d", "local_velocity", "foot_contact")


@constraints(
    Relation(("width", "heads"), lambda w, h: w % h == 0, "{width} to be a multiple of {heads}"),
    width=POSITIVE_INT, depth=POSITIVE_INT, heads=POSITIVE_INT, mlp_dim=POSITIVE_INT,
    head_hidden=NON_NEGATIVE_INT, dropout=BELOW_ONE, dropped_inputs=each(one_of(*BODY_GROUPS)),
    compute_dtype=one_of(*COMPUTE_DTYPES),
)
@dataclasses.dataclass(frozen=True)
class ModelConfig:
    width: int = 256
    depth: int = 4
    heads: int = 4
    mlp_dim: int = 1024
    head_hidden: int = 128  # 0: the head is one Dense layer
    dropout: float = 0.1
    causal: bool = False  # bidirectional by default: the whole clip is available
    relative_velocity: bool = True  # subtract the root's local velocity from every joint's (input)
    # body groups zeroed at the input (ric, rot6d, local_velocity, foot_contact); foot contacts are
    # measured in the world, so they carry the root motion that pelvis-centred inputs lack
    dropped_inputs: tuple[str, ...] = ("foot_contact",)
    # 'bfloat16': matmuls in bf16; layer-norm statistics, the softmax, the outputs and the loss
    # stay float32
    compute_dtype: str = "float32"


@constraints(
    kind=one_of("l1_smooth", "l1", "l2"), beta=POSITIVE, yaw_weight=NON_NEGATIVE,
    velocity_weight=NON_NEGATIVE, height_weight=NON_NEGATIVE, trajectory_weight=NON_NEGATIVE,
)
@dataclasses.dataclass(frozen=True)
class LossConfig:
    kind: str = "l1_smooth"  # l1_smooth | l1 | l2, on normalised root features
    beta: float = 1.0  # smooth-L1 transition (normalised units)
    yaw_weight: float = 1.0
    velocity_weight: float = 1.0
    height_weight: float = 1.0
    trajectory_weight: float = 0.5  # x mean planar position error (m) of the integrated window


@constraints(
    lr=NON_NEGATIVE, b1=BELOW_ONE, b2=BELOW_ONE, weight_decay=NON_NEGATIVE,
    warmup_steps=NON_NEGATIVE_INT, final_lr_fraction=NON_NEGATIVE, clip_norm=NON_NEGATIVE,
)
@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 2e-4
    b1: float = 0.9
    b2: float = 0.99
    weight_decay: float = 1e-4
    warmup_steps: int = 1000
    final_lr_fraction: float = 0.05  # cosine decay to lr x this at the last step
    clip_norm: float = 1.0  # 0: no clipping


@constraints(
    Relation(("min_window", "max_window"), lambda a, b: a <= b, "{min_window} <= {max_window}"),
    min_window=POSITIVE_INT, max_window=POSITIVE_INT, start_probability=PROBABILITY,
    min_clip=POSITIVE_INT, batch_size=POSITIVE_INT, split=NON_EMPTY, eval_split=NON_EMPTY,
)
@dataclasses.dataclass(frozen=True)
class DataConfig:
    min_window: int = 64  # feature rows; a window's length is uniform in [min, max] ...
    max_window: int = 196  # ... cut to the clip's length (batches are padded to max_window)
    start_probability: float = 0.0  # share of windows forced to start at the clip's row 0
    min_clip: int = 16  # clips with fewer rows are skipped
    batch_size: int = 64
    split: str = "train"
    eval_split: str = "test"


@constraints(
    steps=POSITIVE_INT, log_every=POSITIVE_INT, checkpoint_every=POSITIVE_INT,
    seed=NON_NEGATIVE_INT, devices=NON_NEGATIVE_INT,
)
@dataclasses.dataclass(frozen=True)
class RunConfig:
    steps: int = 100_000
    log_every: int = 100
    checkpoint_every: int = 5_000
    seed: int = 0
    devices: int = 0  # 0: all available devices on the data mesh


@dataclasses.dataclass(frozen=True)
class TrajectoryConfig:
    model: ModelConfig = ModelConfig()
    loss: LossConfig = LossConfig()
    optim: OptimConfig = OptimConfig()
    data: DataConfig = DataConfig()
    run: RunConfig = RunConfig()


register_kind("trajectory", TrajectoryConfig)

PAPER = TrajectoryConfig()

CPU_SMALL = TrajectoryConfig(
    model=ModelConfig(width=64, depth=2, heads=4, mlp_dim=128, head_hidden=64, dropout=0.0),
    optim=OptimConfig(lr=1e-3, warmup_steps=100),
    data=DataConfig(min_window=32, max_window=128, batch_size=16),
    run=RunConfig(steps=1_500, log_every=50, checkpoint_every=500),
)

PRESETS = {"paper": PAPER, "cpu_small": CPU_SMALL}


def get_config(name_or_path: str = "cpu_small", overrides=()) -> TrajectoryConfig:
    return apply_overrides(load_config(name_or_path, PRESETS), list(overrides))


def config_from_dict(d: dict) -> TrajectoryConfig:
    return from_dict(TrajectoryConfig, d, "trajectory config")
