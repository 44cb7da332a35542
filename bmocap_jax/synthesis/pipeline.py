"""Poses -> evolution -> filtering -> SLERP motions -> trajectory -> 263-dim features: the one
place that strings the synthesis stages together (no file IO; `stages/synth.py` is the sharded,
resumable driver around it). See docs/synthesis.md#the-synthesis-pipeline.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import numpy as np

from bmocap_jax import rng
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.synthesis import interpolation
from bmocap_jax.synthesis.evolution import EvolutionParams, EvolutionResult, evolve

RecoverFn = Callable[
    [np.ndarray], np.ndarray
]  # (B, T, 263) features -> same with the root replaced


@dataclasses.dataclass(frozen=True)
class SynthesisParams:
    multiplier: float = 64.0  # synthetic feature rows per real row
    frames: int = interpolation.NUM_FRAMES  # SLERP frames per motion (65 -> 64 rows)
    expected_growth: float = 11.0  # population growth over G generations, to size the sources
    min_source_poses: int = 10
    max_source_poses: int = 400
    hierarchical: bool = False  # interpolation frame parents (False: the released data's)
    mode: str = "reference"  # codec mode of the written features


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


def _pad_batch(x: np.ndarray) -> np.ndarray:
    extra = _bucket(x.shape[0]) - x.shape[0]
    return np.concatenate([x, np.repeat(x[:1], extra, axis=0)]) if extra else x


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
    features: np.ndarray, recover: RecoverFn | None, mode: str
) -> np.ndarray:
    """Replace root features by the model's (`recover` decides which; the height is always kept),
    then re-encode the decoded
    motion so every feature group agrees with the new trajectory. Without a model the root
    stays still (the ablation)."""
    if recover is None:
        return features
    p = features.shape[0]
    recovered = _pad_batch(recover(features))
    recovered[..., codec.LAYOUT.root_height] = _pad_batch(features)[..., codec.LAYOUT.root_height]
    joints = codec.decode(recovered)  # (P, T-1, 22, 3)
    full = np.asarray(_restore_batch(joints, recovered))[:p]  # (P, T, 22, 3)
    return encode_motions(full, mode)


def synthesize(
    key: jax.Array,
    clip_joints: list[np.ndarray],
    params: SynthesisParams,
    evolution: EvolutionParams,
    prior,
    recover: RecoverFn | None,
    clip_indices: np.ndarray | None = None,
) -> dict:
    """Synthetic motions from a list of source clips (each its own largefiles group).

    `clip_indices` (global index of each clip in the dataset) seed each clip's evolution and
    pose subset, so a clip gives the same motions whichever shard it is processed in.

    Returns features (P, 64, 263), new_joints (P, 64, 22, 3) and provenance arrays (group,
    start/end pose generation and base-parent rows) plus the evolution statistics.
    """
    frames = [source_frames(j.shape[0], params) for j in clip_joints]
    poses = np.concatenate([j[f] for j, f in zip(clip_joints, frames)]).astype(np.float32)
    groups = np.concatenate([np.full(len(f), g) for g, f in enumerate(frames)])
    ids = np.arange(len(clip_joints)) if clip_indices is None else np.asarray(clip_indices)
    result = evolve(key, poses, evolution, prior, groups=groups, key_ids=ids)
    wanted = np.array([motions_wanted(j.shape[0] - 1, params) for j in clip_joints])
    paired = pair_population(result, wanted, rng.stream_key(key, "data"), ids)
    motions = np.asarray(
        interpolation.interpolate_pairs(
            paired.start, paired.end, params.frames, params.hierarchical
        )
    )
    features = features_with_trajectory(encode_motions(motions, params.mode), recover, params.mode)
    new_joints = np.asarray(codec.decode(_pad_batch(features)))[: features.shape[0]]
    return {
        "features": features,
        "new_joints": new_joints,
        "group": paired.group,
        "start_generation": result.generation[paired.start_row],
        "end_generation": result.generation[paired.end_row],
        "start_score": result.score[paired.start_row],
        "end_score": result.score[paired.end_row],
        "source_poses": np.array([len(f) for f in frames]),
        "population": np.bincount(result.group, minlength=len(clip_joints)),
        "wanted": wanted,
        "stats": result.stats,
    }
