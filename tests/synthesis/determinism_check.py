"""Run by tests/synthesis/test_determinism.py in its own process with XLA's optimisations on,
as users compile (the suite turns most of them off to compile fast, and the unoptimised
programs round a few coordinates 1 ulp differently for some shapes). Prints one JSON line.

    python determinism_check.py SHARED_DATA TOY_ROOT
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import numpy as np

from bmocap_jax.data import humanml3d as layout
from bmocap_jax.stages import pose_prior
from bmocap_jax.synthesis import evolution as ev
from bmocap_jax.synthesis import pipeline

CLIPS = ("000000", "012314")


def _equal(a, b) -> bool:
    return a.shape == b.shape and bool(np.array_equal(a, b))


def main(shared: Path, toy_root: Path) -> dict:
    prior = pose_prior.load_pose_prior(shared / "pose_prior")
    samples = shared / "humanml3d_samples"
    poses = np.concatenate([layout.load_joints(samples, c) for c in CLIPS]).astype(np.float32)
    out = {}
    # chunk and capacity: one 256-pair chunk at capacity 1024 vs 1024-pair chunks at 4096
    small = ev.evolve(None, poses[:40], ev.EvolutionParams(generations=2), prior)
    large = ev.evolve(None, poses[:40], ev.EvolutionParams(generations=2, pair_chunk=1024),
                      prior, capacity=4096)
    out["grew"] = len(small.poses) > 40
    out["chunk_capacity_poses"] = _equal(small.poses, large.poses)
    out["chunk_capacity_scores"] = _equal(small.score, large.score)
    # 64-pair chunks, G = 3, with Mer on: a prefix of a 4-generation run in 1024-pair chunks
    # (the program compiled above: fewer compiles)
    short = ev.evolve(None, poses, ev.EvolutionParams(generations=3, pair_chunk=64), prior,
                      capacity=4096)
    longer = ev.evolve(None, poses, ev.EvolutionParams(generations=4, pair_chunk=1024), prior,
                       capacity=4096)
    n = len(short.poses)
    out["multi_chunk"] = bool(short.stats.candidates.sum(0)[-1] > 2 * 64)
    out["prefix_poses"] = len(longer.poses) > n and _equal(short.poses, longer.poses[:n])
    out["prefix_parents"] = _equal(short.parent_index, longer.parent_index[:n])
    # a largefiles group gives the same motions alone and inside a larger shard
    clips = [c.joints for c in layout.load_split(toy_root, "all", joints=True).clips[:6]]
    params = dataclasses.replace(
        pipeline.SynthesisParams(min_source_poses=6, max_source_poses=40, group_clips=2),
        multiplier=8.0, expected_growth=1.5,
    )
    evolution = ev.EvolutionParams(generations=2)
    key = jax.random.key(0)
    alone = pipeline.synthesize(key, clips[:2], params, evolution, prior, None, np.arange(2))
    shard = pipeline.synthesize(key, clips, params, evolution, prior, None, np.arange(6))
    m = len(alone["group"])
    out["shard_blocks"] = bool(len(shard["group"]) > pipeline.MOTION_BLOCK > m)
    out["shard_groups"] = bool(len(shard["population"]) == 3 and (shard["group"][:m] == 0).all())
    out["shard_features"] = _equal(shard["features"][:m], alone["features"])
    out["on_the_floor"] = bool(np.abs(shard["new_joints"][..., 1].min(-1)).max() < 2e-5)
    return out


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1]), Path(sys.argv[2]))))
