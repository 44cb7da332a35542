"""Evolution speed: children made and checked per second, one generation at paper settings.

    python benchmarks/bench_evolution.py [--population 2000] [--full]

One generation (F 0.2, MRL 0.8, SDL 50, no global mutation, Th 13) on a population of the
shared HumanML3D frames (turned about Y to reach the size), timed after compilation; --full
also times the whole 11-generation run. Anchor, measured on a 2-core machine like this one:
EvoSkeleton's one_iteration makes 926 candidates/s and keeps 627 survivors/s (67.75%) for
population 2,000 there (0.86 s per generation); target >= 100x. EvoSkeleton itself is not
runnable here (removed NumPy/SciPy APIs), so the anchor figure is the comparison.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))

from benchmarks._synth_common import (  # noqa: E402
    best_time,
    machine,
    prior_dir,
    real_poses,
    table,
    yaw_copies,
)
from bmocap_jax.stages.pose_prior import load_pose_prior
from bmocap_jax.synthesis import evolution as ev

ANCHOR_CANDIDATES = 926.0
ANCHOR_SURVIVORS = 627.0


def one_generation(prior, poses: np.ndarray, params: ev.EvolutionParams):
    """A callable running one generation on a fixed population, and its (candidates, kept)."""
    dirs, lengths, score = ev.initial_state(prior, poses)
    capacity = ev.capacity_bucket(
        ev.population_bound(len(poses), ev.EvolutionParams(generations=1))
    )
    pop = ev._fill(capacity, poses, dirs, lengths, score)
    pop = jax.tree.map(lambda x: jnp.asarray(np.stack([x])), pop)
    table_ = ev.pairs_per_size(params.fraction, capacity)
    max_pairs = int(table_[-1])
    chunk = ev.BLOCK * min(-(-params.pair_chunk // ev.BLOCK), -(-max_pairs // ev.BLOCK))
    keys = jnp.stack([jax.random.key(params.seed)])
    traced = ev.step_params(params)

    def run():
        new, (cand, kept) = ev.STEP(
            prior, traced, table_, keys, np.int32(1), pop, max_pairs=max_pairs, chunk=chunk
        )
        jax.block_until_ready(new)
        return int(cand[0]), int(kept[0])

    return run


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--population", type=int, default=2000)
    ap.add_argument("--full", action="store_true", help="also time the 11-generation paper run")
    args = ap.parse_args(argv)
    prior = load_pose_prior(prior_dir())
    poses = yaw_copies(real_poses(), args.population)
    params = ev.EvolutionParams()
    run = one_generation(prior, poses, params)
    t0 = time.perf_counter()
    cand, kept = run()  # compile + first run
    compile_s = time.perf_counter() - t0
    t = best_time(run, repeats=10)
    rows = [
        (
            "EvoSkeleton one_iteration (anchor)",
            args.population,
            "0.86",
            f"{ANCHOR_CANDIDATES:,.0f}",
            f"{ANCHOR_SURVIVORS:,.0f}",
            "67.75%",
            "1x",
        ),
        (
            "bmocap_jax one generation (jit)",
            args.population,
            f"{t:.3f}",
            f"{cand / t:,.0f}",
            f"{kept / t:,.0f}",
            f"{100 * kept / cand:.2f}%",
            f"{cand / t / ANCHOR_CANDIDATES:,.0f}x",
        ),
    ]
    if args.full:
        t0 = time.perf_counter()
        ev.evolve(None, poses, params, prior)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = ev.evolve(None, poses, params, prior)
        full = time.perf_counter() - t0
        s = res.stats
        c_all = int(s.candidates.sum())
        rows.append(
            (
                f"bmocap_jax evolve G=11 ({args.population} -> {len(res.poses)})",
                args.population,
                f"{full:.2f}",
                f"{c_all / full:,.0f}",
                f"{int(s.kept.sum()) / full:,.0f}",
                f"{100 * s.overall_retention:.2f}%",
                f"{c_all / full / ANCHOR_CANDIDATES:,.0f}x",
            )
        )
        print(f"full run: first call {first:.1f} s (with compile), second {full:.2f} s")
    print(
        f"machine: {machine()}; device: {jax.devices()[0].device_kind} x{jax.device_count()}; "
        f"one-generation compile+first run {compile_s:.1f} s"
    )
    print(
        table(
            rows,
            (
                "implementation",
                "population",
                "s/generation",
                "candidates/s",
                "survivors/s",
                "kept",
                "vs anchor",
            ),
        )
    )


if __name__ == "__main__":
    main()
