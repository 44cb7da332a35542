"""Trajectory-recovery configuration: model, loss, optimiser, data and run fields, with the
presets `paper` (the paper gives no numbers: every one is our choice) and `cpu_small`.
See docs/trajectory.md#configs.
"""

from __future__ import annotations

import dataclasses

from bmocap_jax.configs.base import apply_overrides, from_dict, load_config, to_dict  # noqa: F401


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


@dataclasses.dataclass(frozen=True)
class LossConfig:
    kind: str = "l1_smooth"  # l1_smooth | l1 | l2, on normalised root features
    beta: float = 1.0  # smooth-L1 transition (normalised units)
    yaw_weight: float = 1.0
    velocity_weight: float = 1.0
    height_weight: float = 1.0
    trajectory_weight: float = 0.5  # x mean planar position error (m) of the integrated window


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 2e-4
    b1: float = 0.9
    b2: float = 0.99
    weight_decay: float = 1e-4
    warmup_steps: int = 1000
    final_lr_fraction: float = 0.05  # cosine decay to lr x this at the last step
    clip_norm: float = 1.0  # 0: no clipping


@dataclasses.dataclass(frozen=True)
class DataConfig:
    min_window: int = 64  # feature rows; a window's length is uniform in [min, max] ...
    max_window: int = 196  # ... cut to the clip's length (batches are padded to max_window)
    start_probability: float = 0.0  # share of windows forced to start at the clip's row 0
    min_clip: int = 16  # clips with fewer rows are skipped
    batch_size: int = 64
    split: str = "train"
    eval_split: str = "test"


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
