"""End-to-end synthesis speed: synthetic frames written per second, and the projected time for
the paper's 64x HumanML3D scale.

    python benchmarks/bench_synth.py [--clips 56] [--multiplier 4] [--trajectory WORKDIR]

Runs `bmocap synth` (the library call) twice on the embedded dataset in one process: a cold run
(compilation included) and a warm run into a new folder (compiled functions reused), with the
paper's evolution settings (G 11, F 0.2, MRL 0.8, SDL 50, Th 13) and the Akhter & Black prior.
HumanML3D holds 4,117,224 feature frames (originals and mirrors), so the paper's 64x is about
263 million synthetic frames. Runtime: a few minutes.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._synth_common import machine, prior_dir  # noqa: E402
from bmocap_jax.data import toy  # noqa: E402
from bmocap_jax.stages import pose_prior, synth  # noqa: E402
from bmocap_jax.synthesis import pipeline  # noqa: E402

HUMANML3D_FRAMES = 4_117_224


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=56)
    parser.add_argument("--multiplier", type=float, default=4.0)
    parser.add_argument(
        "--trajectory", type=Path, default=None, help="a trained trajectory model (optional)"
    )
    args = parser.parse_args()
    prior = pose_prior.load_pose_prior(prior_dir())
    cfg = dataclasses.replace(
        synth.SynthConfig(), synthesis=pipeline.SynthesisParams(multiplier=args.multiplier)
    )
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        toy.write_toy_dataset(tmp / "toy", clips=args.clips, seed=0, holdout=(), progress=False)
        rows = []
        for name in ("cold", "warm"):
            t0 = time.perf_counter()
            summary = synth.synthesize_dataset(
                tmp / "toy", tmp / name, cfg, prior, args.trajectory, progress=False
            )
            seconds = time.perf_counter() - t0
            rows.append((name, summary, seconds))
    print(f"machine: {machine()}")
    print(
        f"{args.clips} source clips, multiplier {args.multiplier:g}, trajectory "
        f"{'model' if args.trajectory else 'none (still root)'}; "
        "Akhter & Black prior, paper evolution settings"
    )
    print(
        "| run | source frames | synthetic frames | motions | retention | seconds | frames/s | "
        "projected 64x HumanML3D |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, s, sec in rows:
        fps = s["frames"] / sec
        hours = 64 * HUMANML3D_FRAMES / fps / 3600
        print(
            f"| {name} | {s['source_frames']:,} | {s['frames']:,} | {s['motions']:,} | "
            f"{s['retention']:.1%} | "
            f"{sec:.1f} | {fps:,.0f} | {hours:.1f} h |"
        )


if __name__ == "__main__":
    main()
