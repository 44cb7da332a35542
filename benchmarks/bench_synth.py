"""End-to-end synthesis speed: synthetic frames written per second, and the projected time for
the paper's 64x HumanML3D scale.

    python benchmarks/bench_synth.py [--clips 56] [--multiplier 4] [--trajectory WORKDIR]
        [--stage-runs 5]

Runs `bmocap synth` (the library call) twice on the embedded dataset in one process: a cold run
(compilation included) and a warm run into a new folder (compiled functions reused), with the
paper's evolution settings (G 11, F 0.2, MRL 0.8, SDL 50, Th 13) and the Akhter & Black prior.
HumanML3D holds 4,117,224 feature frames (originals and mirrors), so the paper's 64x is about
263 million synthetic frames.

A second table splits the warm run into its stages: `--stage-runs` more warm runs of the same
workload, each into a new folder, with the stage functions of the library wrapped in place
(`StageTimer`: each call timed until its JAX outputs are ready; nested calls booked under
"stage / part" and left out of the outer row). Seconds are the mean over those runs; "other"
is the end-to-end time that no timed function covers. Runtime: a few minutes.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._synth_common import StageTimer, machine, prior_dir, table  # noqa: E402
from bmocap_jax import fileio  # noqa: E402
from bmocap_jax.data import humanml3d as layout  # noqa: E402
from bmocap_jax.data import toy  # noqa: E402
from bmocap_jax.features import humanml3d as codec  # noqa: E402
from bmocap_jax.features import normalization  # noqa: E402
from bmocap_jax.stages import pose_prior, synth  # noqa: E402
from bmocap_jax.synthesis import interpolation, pipeline  # noqa: E402

HUMANML3D_FRAMES = 4_117_224

# (module, function, stage): the functions the breakdown times, as synthesize_dataset calls them
STAGES = (
    (layout, "load_split", "load source clips"),
    (layout, "load_joints", "read .npy clips"),
    (layout, "load_features", "read .npy clips"),
    (pipeline, "evolve", "evolution (incl. prior checks)"),
    (pipeline, "pair_population", "pairing + lineage"),
    (pipeline, "source_lineage", "pairing + lineage"),
    (interpolation, "interpolate_pairs", "motions: IK + SLERP + FK"),  # (before block_features)
    (interpolation, "ground_each_frame", "motions: grounding"),
    (pipeline, "block_features", "motions (IK + SLERP + FK, grounding) + feature encoding"),
    (pipeline, "features_with_trajectory", "trajectory"),
    (pipeline, "encode_motions", "feature encoding (263-dim)"),
    (codec, "decode", "decode features -> new_joints"),
    (synth, "_write_shard", "write shard"),
    (synth, "_wait_for_write", "waiting for the writer thread"),
    (fileio, "write_many", "write clips (.npy)"),
    (synth, "_file_record", "sha256 of the files"),
    (synth, "finalize", "finalize"),
    (synth, "group_averaged_stats", "Mean/Std"),  # (before the shards held moments)
    (normalization, "feature_moments", "feature moments for Mean/Std"),
    (normalization, "merge_moments", "Mean/Std from the shards' moments"),
    (synth, "physics_comparison", "physics comparison"),
)
FIXED = ("load source clips", "finalize")  # stages that do not grow with the motions written
OWN = {  # what a stage's own row holds when its parts have rows of their own
    "load source clips": "split file, checks",
    "write shard": "provenance .npz, manifest .json",
    "finalize": "split files, provenance.json",
}


def stage_rows(seconds: dict[str, float], total: float, frames: int,
               background: set[str] = frozenset()) -> list[tuple]:
    """Table rows: each stage (parts indented under it), "other", and the end-to-end total.
    Stages in `background` ran on a second thread: marked, and not taken from "other"."""
    parents = {path.split(" / ")[0] for path in seconds if " / " in path}
    rows = []
    for path, sec in seconds.items():
        *outer, name = path.split(" / ")
        if outer:
            label = "&nbsp;&nbsp;" * len(outer) + "- " + name
        elif name in parents:
            label = f"{name}: {OWN.get(name, 'rest')}"
        else:
            label = name
        if path in background and not outer:
            label += " [writer thread]"
        inclusive = sum(v for p, v in seconds.items() if p == path or p.startswith(path + " / "))
        rows.append((label, sec, inclusive if name in parents and not outer else None,
                     not name.startswith("waiting")))
    other = total - sum(v for p, v in seconds.items() if p not in background)
    rows += [("other (main thread outside the timed functions)", other, None, False),
             ("end-to-end", total, None, True)]
    return [
        (label, f"{sec:.3f}", f"{sec / total:.1%}",
         "" if inclusive is None else f"{inclusive:.3f}",
         f"{frames / sec:,.0f}" if fps and sec >= 0.001 else "")
        for label, sec, inclusive, fps in rows
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=56)
    parser.add_argument("--multiplier", type=float, default=4.0)
    parser.add_argument(
        "--trajectory", type=Path, default=None, help="a trained trajectory model (optional)"
    )
    parser.add_argument(
        "--stage-runs", type=int, default=5, help="warm runs timed stage by stage (mean)"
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
        timer, staged = StageTimer(), 0.0
        with timer.active():
            for module, attr, stage in STAGES:
                if hasattr(module, attr):  # (a library from before a function existed)
                    timer.patch(module, attr, stage)
            for run in range(args.stage_runs):
                t0 = time.perf_counter()
                staged_summary = synth.synthesize_dataset(
                    tmp / "toy", tmp / f"staged{run}", cfg, prior, args.trajectory, progress=False
                )
                staged += time.perf_counter() - t0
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
    if args.stage_runs < 1:
        return
    n = args.stage_runs
    mean = {path: sec / n for path, sec in timer.seconds.items()}
    frames = staged_summary["frames"]
    print()
    print(
        f"warm run by stage: mean of {n} more warm runs ({staged / n:.2f} s, "
        f"{frames * n / staged:,.0f} frames/s end to end with the timers)"
    )
    print(table(stage_rows(mean, staged / n, frames, timer.background),
                ("stage", "seconds", "share", "stage total", "frames/s of the stage alone")))
    if timer.background:
        print("[writer thread]: a shard's files are written while the next shard is synthesised; "
              "these rows overlap the others (the main thread's rows add up to the end-to-end)")
    fixed = sum(v for p, v in mean.items() if p.split(" / ")[0] in FIXED)
    print(
        f"without {' and '.join(FIXED)} ({fixed:.2f} s, costs that stop growing with the "
        f"dataset: finalize reads at most {synth.PHYSICS_CLIPS:,} clips of each set): "
        f"{frames / (staged / n - fixed):,.0f} frames/s"
    )
    steady = frames / (staged / n - fixed)
    print(
        f"projected 64x HumanML3D ({64 * HUMANML3D_FRAMES / 1e6:,.0f}M frames) at that rate: "
        f"{64 * HUMANML3D_FRAMES / steady / 3600:.2f} h (plus a few seconds of fixed costs: "
        "finalize's bounded read-back, and reading HumanML3D's source joints once)"
    )


if __name__ == "__main__":
    main()
