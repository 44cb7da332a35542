"""Pose-prior check speed: the jitted, vmapped jnp check against the per-pose NumPy port.

    python benchmarks/bench_prior.py [--poses 65536] [--numpy-poses 400]

Both run in the same process on the same poses (the shared HumanML3D frames, turned about Y
and perturbed), so the ratio is meaningful on a noisy machine. Anchor: the
public NumPy port (PosePriorPython) checks 795 poses/s on a 2-core machine like this one;
target >= 100x.
"""

from __future__ import annotations

import argparse
import sys

import jax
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
from bmocap_jax.synthesis import prior as pr
from tests.synthesis import numpy_prior

ANCHOR = 795.0  # poses/s, PosePriorPython on a 2-core machine like this one


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=65536)
    ap.add_argument("--numpy-poses", type=int, default=400)
    args = ap.parse_args(argv)
    prior = load_pose_prior(prior_dir())
    ref = numpy_prior.NumpyPrior(prior_dir())
    joints = yaw_copies(real_poses(), args.poses)
    joints += np.random.default_rng(1).normal(0, 0.01, joints.shape).astype(np.float32)
    p17 = np.asarray(pr.humanml_to_prior17(joints))

    check17 = lambda: pr.check_akhter17(prior, p17).block_until_ready()
    check22 = lambda: pr.check_humanml22(prior, joints).block_until_ready()
    check17(), check22()  # compile
    t17, t22 = best_time(check17, repeats=5), best_time(check22, repeats=5)
    sub = np.swapaxes(p17[: args.numpy_poses], 1, 2).astype(np.float64)
    t_np = best_time(lambda: numpy_prior.is_valid_many(sub, ref), repeats=1)
    same = np.array_equal(
        numpy_prior.is_valid_many(sub, ref),
        np.asarray(pr.check_akhter17(prior, p17[: args.numpy_poses])),
    )

    np_rate = args.numpy_poses / t_np
    rows = [
        (
            "numpy per-pose port (tests/synthesis/numpy_prior.py)",
            args.numpy_poses,
            f"{t_np:.3f}",
            f"{np_rate:,.0f}",
            "1.0x",
            f"{np_rate / ANCHOR:.2f}x",
        ),
        (
            "jnp check_akhter17 (jit + vmap)",
            args.poses,
            f"{t17:.3f}",
            f"{args.poses / t17:,.0f}",
            f"{args.poses / t17 / np_rate:,.0f}x",
            f"{args.poses / t17 / ANCHOR:,.0f}x",
        ),
        (
            "jnp check_humanml22 (adapter, 13 bones)",
            args.poses,
            f"{t22:.3f}",
            f"{args.poses / t22:,.0f}",
            f"{args.poses / t22 / np_rate:,.0f}x",
            f"{args.poses / t22 / ANCHOR:,.0f}x",
        ),
    ]
    print(
        f"machine: {machine()}; device: {jax.devices()[0].device_kind} x{jax.device_count()}; "
        f"flags equal to the numpy port: {same}"
    )
    print(
        table(
            rows,
            (
                "implementation",
                "poses",
                "seconds",
                "poses/s",
                "vs numpy (same run)",
                f"vs anchor {ANCHOR:.0f}/s",
            ),
        )
    )


if __name__ == "__main__":
    main()
