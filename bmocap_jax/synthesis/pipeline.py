"""Poses -> evolution -> filtering -> SLERP motions -> trajectory -> 263-dim features: the one
place that strings the synthesis stages together (no file IO; `stages/synth.py` is the sharded,
resumable driver around it). See docs/synthesis.md#the-synthesis-pipeline.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax import rng
from bmocap_jax.errors import ConfigError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.synthesis import interpolation
from bmocap_jax.synthesis.evolution import EvolutionParams, EvolutionResult, evolve

RecoverFn = Callable[
    [np.ndarray], np.ndarray
]  # (B, T, 263) features -> same with the root replaced
HEIGHTS = ("ground", "trajectory", "fixed")  # how each frame's root height is set
MOTION_BLOCK = 64  # motions are computed in fixed blocks of this many (same bits in any shard)


@dataclasses.dataclass(frozen=True)
class SynthesisParams:
    multiplier: float = 64.0  # synthetic feature rows per real row
    frames: int = interpolation.NUM_FRAMES  # SLERP frames per motion (65 -> 64 rows)
    expected_growth: float = 11.0  # population growth over G generations, to size the sources
    min_source_poses: int = 10
    max_source_poses: int = 400
    hierarchical: bool = False  # interpolation frame parents (False: the released data's)
    mode: str = "reference"  # codec mode of the written features
    # "ground": every frame shifted so its lowest joint is on the floor; "trajectory": the
    # trajectory model's height, applied to every joint; "fixed": the first pose's (ablation)
    height: str = "ground"
    group_clips: int = 16  # largefiles group: this many consecutive source clips evolve together
    # with a trajectory model: the stance foot's horizontal speed is held to at most this (m/s;
    # physics.SPEED_THRESHOLD counts 0.5 as skating); 0 leaves the model's trajectory as it is
    max_stance_speed: float = 0.1

    def __post_init__(self) -> None:
        if self.height not in HEIGHTS:
            raise ConfigError(f"height must be one of {HEIGHTS}, got {self.height!r}")
        if self.group_clips < 1:
            raise ConfigError(f"group_clips must be at least 1, got {self.group_clips}")
        if not self.max_stance_speed >= 0:
            raise ConfigError(f"max_stance_speed must be >= 0, got {self.max_stance_speed}")


def motions_wanted(rows: int, params: SynthesisParams) -> int:
    return max(1, math.ceil(params.multiplier * rows / (params.frames - 1)))


def source_frames(num_frames: int, params: SynthesisParams) -> np.ndarray:
    """Evenly spaced frame indices of a clip used as the initial population."""
    wanted = motions_wanted(max(num_frames - 1, 1), params)
    n = math.ceil(2 * wanted / params.expected_growth)
    n = int(min(num_frames, params.max_source_poses, max(params.min_source_poses, n)))
    return np.unique(np.linspace(0, num_frames - 1, n).round().astype(np.int64))


@dataclasses.dataclass(frozen=True)
class PairedPoses:
    start: np.ndarray  # (P, 22, 3)
    end: np.ndarray  # (P, 22, 3)
    group: np.ndarray  # (P,) group ordinal
    start_row: np.ndarray  # (P,) row of the start pose in the evolution result
    end_row: np.ndarray  # (P,)


def clip_groups(clip_indices, group_clips: int) -> np.ndarray:
    """Largefiles group of each source clip from its global index: clips g * group_clips ..
    (g + 1) * group_clips - 1 of the split form group g (independent of sharding)."""
    return np.asarray(clip_indices, np.int64) // group_clips


def pair_population(
    result: EvolutionResult, wanted: np.ndarray, key: jax.Array, key_ids: np.ndarray
) -> PairedPoses:
    """Per group: keep 2 x wanted[g] poses (a seeded subset in population order, all of them if
    there are fewer), split in halves and pair in order."""
    starts, ends, groups = [], [], []
    for g in range(len(result.group_ids)):
        rows = np.flatnonzero(result.group == g)
        need = 2 * int(wanted[g])
        if len(rows) > need:
            perm = np.asarray(
                jax.random.permutation(jax.random.fold_in(key, int(key_ids[g])), len(rows))
            )
            rows = np.sort(rows[perm[:need]])
        pairs = rows[interpolation.pair_by_halves(len(rows))]
        starts.append(pairs[:, 0])
        ends.append(pairs[:, 1])
        groups.append(np.full(len(pairs), g))
    start_row = np.concatenate(starts) if starts else np.zeros(0, np.int64)
    end_row = np.concatenate(ends) if ends else np.zeros(0, np.int64)
    return PairedPoses(
        result.poses[start_row],
        result.poses[end_row],
        np.concatenate(groups) if groups else np.zeros(0, np.int64),
        start_row,
        end_row,
    )


def _bucket(p: int) -> int:
    """Batch sizes are padded to powers of two (>= 64) so that few shapes are compiled."""
    return max(64, 1 << max(0, (p - 1).bit_length()))


def _pad_batch(x: np.ndarray, size: int | None = None) -> np.ndarray:
    """x padded with copies of its first row to `size` rows (default: its bucket)."""
    extra = (_bucket(x.shape[0]) if size is None else size) - x.shape[0]
    return np.concatenate([x, np.repeat(x[:1], extra, axis=0)]) if extra else x


@jax.jit
def _limit_slide(motions, max_speed):
    return interpolation.limit_stance_slide(motions, max_speed)


@jax.jit
def _restore_batch(joints, features):
    return jax.vmap(codec.restore_dropped_frame)(joints, features)


def encode_motions(motions: np.ndarray, mode: str) -> np.ndarray:
    """(P, T, 22, 3) -> (P, T-1, 263) features (batch padded to a bucket: few compiles)."""
    p = motions.shape[0]
    padded = _pad_batch(motions)
    lengths = np.full((padded.shape[0],), motions.shape[1], np.int32)
    feats, _ = codec.encode_batch(padded, lengths, mode=mode)
    return np.asarray(feats)[:p]


def features_with_trajectory(
    features: np.ndarray, recover: RecoverFn | None, mode: str, height: str = "ground",
    max_stance_speed: float = 0.0,
) -> np.ndarray:
    """Replace root features by the model's (`recover` decides which), then re-encode the decoded
    motion so every feature group agrees with the new trajectory. The height is the encoded one
    unless `height == "trajectory"`: then every joint (ric included) moves with the predicted
    root height. `max_stance_speed` > 0 holds the stance foot back where the model's planar
    velocity would make it skate (`interpolation.limit_stance_slide`). Without a model the root
    stays still (the ablation)."""
    if recover is None:
        return features
    p = features.shape[0]
    padded = _pad_batch(features)
    recovered = _pad_batch(recover(features))
    h = codec.LAYOUT.root_height
    lift = recovered[..., h] - padded[..., h]  # (P, T-1, 1) predicted minus encoded height
    recovered[..., h] = padded[..., h]
    joints = np.array(codec.decode(recovered))  # (P, T-1, 22, 3); the body stays on its pelvis
    if height == "trajectory":
        joints[..., 1] += lift
    full = _restore_batch(joints, recovered)  # (P, T, 22, 3)
    if max_stance_speed > 0:
        full = _limit_slide(full, max_stance_speed)
    return encode_motions(np.asarray(full)[:p], mode)


@partial(jax.jit, static_argnames=("frames", "hierarchical", "ground", "mode"))
def block_features(start, end, frames: int, hierarchical: bool, ground: bool, mode: str):
    """Pose pairs (P, 22, 3) -> their motions' features (P, frames-1, 263) in one compiled
    program: IK + SLERP + FK, grounding (with `ground`) and the 263-dim encoding (1.3x faster
    than the three programs one after the other, equal to float32 rounding). Every block of
    every shard runs this one program, so a motion's bits do not depend on its shard."""
    motions = interpolation.interpolate_block(start, end, frames, hierarchical)
    if ground:
        motions = interpolation.ground_each_frame(motions)
    lengths = jnp.full((motions.shape[0],), frames, jnp.int32)
    return codec.encode_batch(motions, lengths, mode=mode)[0]


def motion_block(start, end, params: SynthesisParams, recover: RecoverFn | None):
    """At most MOTION_BLOCK pose pairs -> (features (P, T-1, 263), new_joints (P, T-1, 22, 3)).
    Every call computes a full block (padded), so a motion's bits never depend on its shard."""
    p = start.shape[0]
    start = _pad_batch(np.asarray(start, np.float32), MOTION_BLOCK)
    end = _pad_batch(np.asarray(end, np.float32), MOTION_BLOCK)
    features = np.asarray(block_features(start, end, params.frames, params.hierarchical,
                                         params.height == "ground", params.mode))
    features = features_with_trajectory(
        features, recover, params.mode, params.height, params.max_stance_speed
    )
    new_joints = np.asarray(codec.decode(features))
    return features[:p], new_joints[:p]


def source_lineage(result: EvolutionResult, initial_clip: np.ndarray) -> np.ndarray:
    """(M,) source clip of every pose of `result`: for an initial pose `initial_clip` (one per
    initial pose, in result order), for a child its base parent's (whose torso it carries);
    -1 where the parent is unknown (Mer off)."""
    clip = np.full(len(result.poses), -1, np.int64)
    gen = result.generation
    clip[gen == 0] = initial_clip[: int((gen == 0).sum())]
    for g in range(1, int(gen.max(initial=0)) + 1):
        rows = np.flatnonzero(gen == g)
        parent = result.parent_index[rows]
        clip[rows] = np.where(parent >= 0, clip[np.maximum(parent, 0)], -1)
    return clip


def synthesize(
    key: jax.Array,
    clip_joints: list[np.ndarray],
    params: SynthesisParams,
    evolution: EvolutionParams,
    prior,
    recover: RecoverFn | None,
    clip_indices: np.ndarray | None = None,
    coverage: np.ndarray | None = None,
) -> dict:
    """Synthetic motions from a list of source clips, evolved in largefiles groups of
    `params.group_clips` clips by global index (`clip_groups`).

    `clip_indices` (ascending global index of each clip in the dataset; default 0..n-1) define
    the groups and seed each group's evolution and pose subset (by its first clip's index), so a
    group gives the same motions whichever shard it is processed in, as long as the shard holds
    the whole group. `coverage`: the real (21, 121, 61) bone histograms, for coverage selection.

    Returns features (P, 64, 263), new_joints (P, 64, 22, 3) and provenance arrays (group,
    source clip of each start pose's torso, start/end pose generation and score) plus the
    evolution statistics.
    """
    if params.height == "trajectory" and recover is None:
        raise ConfigError("height='trajectory' needs a trajectory model (or another height)")
    ids = np.arange(len(clip_joints)) if clip_indices is None else np.asarray(clip_indices)
    if np.any(np.diff(ids) <= 0):
        raise ConfigError("clip_indices must be strictly increasing")
    frames = [source_frames(j.shape[0], params) for j in clip_joints]
    poses = np.concatenate([j[f] for j, f in zip(clip_joints, frames)]).astype(np.float32)
    clip_group = clip_groups(ids, params.group_clips)
    pose_clip = np.concatenate([np.full(len(f), c) for c, f in enumerate(frames)])
    group_ids, first = np.unique(clip_group, return_index=True)
    key_ids = ids[first]  # a group is seeded by its first clip's global index
    result = evolve(key, poses, evolution, prior, groups=clip_group[pose_clip], key_ids=key_ids,
                    coverage=coverage)
    clip_wanted = np.array([motions_wanted(j.shape[0] - 1, params) for j in clip_joints])
    wanted = np.bincount(np.searchsorted(group_ids, clip_group), clip_wanted, len(group_ids))
    paired = pair_population(result, wanted.astype(np.int64), rng.stream_key(key, "data"), key_ids)
    lineage = source_lineage(result, pose_clip)
    parts = [
        motion_block(paired.start[i : i + MOTION_BLOCK], paired.end[i : i + MOTION_BLOCK],
                     params, recover)
        for i in range(0, len(paired.group), MOTION_BLOCK)
    ]
    features = np.concatenate([f for f, _ in parts]) if parts else np.zeros(
        (0, params.frames - 1, codec.FEATURE_DIM), np.float32)
    new_joints = np.concatenate([j for _, j in parts]) if parts else np.zeros(
        (0, params.frames - 1, 22, 3), np.float32)
    return {
        "features": features,
        "new_joints": new_joints,
        "group": paired.group,
        "source_clip": lineage[paired.start_row],
        "start_generation": result.generation[paired.start_row],
        "end_generation": result.generation[paired.end_row],
        "start_score": result.score[paired.start_row],
        "end_score": result.score[paired.end_row],
        "source_poses": np.array([len(f) for f in frames]),
        "group_first_clip": first,
        "population": np.bincount(result.group, minlength=len(group_ids)),
        "wanted": wanted,
        "stats": result.stats,
    }
