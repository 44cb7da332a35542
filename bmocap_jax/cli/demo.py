"""`bmocap demo`: the whole pipeline that exists, on the embedded dataset, with figures.

Each stage is a function `(ctx) -> dict` that writes its outputs under the demo folder and
returns the numbers for the summary; `summary.md` and `summary.json` collect them. `--quick` is
the about-a-minute form the tests run; the full form stays under ten minutes on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import io, toy
from bmocap_jax.features import humanml3d as codec

DEFAULT_OUT = Path("bmocap_demo")


@dataclasses.dataclass
class DemoContext:
    out: Path
    quick: bool
    seed: int
    data: Path | None = None  # a real HumanML3D folder to use instead of the embedded dataset
    shared: Path | None = None  # the shared real samples, when present
    results: dict = dataclasses.field(default_factory=dict)

    def path(self, *parts: str) -> Path:
        p = self.out.joinpath(*parts)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p


def _find_shared_samples() -> Path | None:
    import os

    env = os.environ.get("BMOCAP_SHARED_DATA")
    candidates = [Path(env)] if env else []
    here = Path(__file__).resolve()
    candidates += [p.parent / "shared" / "data" for p in here.parents]
    for c in candidates:
        if (c / "humanml3d_samples" / "new_joint_vecs").is_dir():
            return c
    return None


# --------------------------------------------------------------------------------------------
# Stages


def stage_dataset(ctx: DemoContext) -> dict:
    """Generate the embedded dataset (or describe the given real one)."""
    if ctx.data is not None:
        result = layout.load_split(ctx.data, "all")
        return {"dataset": str(ctx.data), "clips": len(result.clips), "problems": len(result.problems)}
    clips = 56 if ctx.quick else 280
    root = ctx.out / "toy_data"
    summary = toy.write_toy_dataset(root, clips=clips, seed=ctx.seed, progress=True)
    ctx.data = root
    return {"dataset": str(root), "clips": summary["clips"], "frames": summary["frames"],
            "families": len(summary["families"]), "splits": summary["splits"]}


def stage_codec(ctx: DemoContext) -> dict:
    """Round trips of the 263-dim codec on the real samples and the dataset."""
    out = {}
    if ctx.shared is not None:
        samples = ctx.shared / "humanml3d_samples"
        loaded = layout.load_clips(samples, ["000000", "012314"], joints=True)
        for clip in loaded.clips:
            dec = float(np.abs(np.asarray(codec.decode(clip.features)) - clip.joints).max())
            full = codec.restore_dropped_frame(clip.joints, clip.features)
            enc = float(np.abs(np.asarray(codec.encode(full)) - clip.features).max())
            out[f"real_{clip.id}"] = {"decode_error_m": dec, "reencode_error": enc}
    # corrected vs reference mode on the dataset: both decode back to the same canonical motion
    result = layout.load_split(ctx.data, "test", joints=True)
    errs = []
    for clip in result.clips[:4]:
        feats = np.asarray(codec.encode(clip.joints, mode="corrected"))
        errs.append(float(np.abs(np.asarray(codec.decode_rotations(feats, mode="corrected")) - np.asarray(codec.decode(feats))).max()))
    out["corrected_mode_fk_vs_ric_m"] = max(errs) if errs else None
    return out


def stage_figures(ctx: DemoContext) -> dict:
    """A contact sheet of one clip per family (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bmocap_jax.skeleton import topology as topo

    result = layout.load_split(ctx.data, "all", joints=True)
    groups = layout.read_groups(ctx.data)
    seen: dict[str, layout.Clip] = {}
    for clip in result.clips:
        seen.setdefault(groups.get(clip.id, "clip"), clip)
    names = sorted(seen)
    cols = 5
    fig = plt.figure(figsize=(2.2 * cols, 2.4 * len(names)))
    for r, name in enumerate(names):
        joints = seen[name].joints
        for c in range(cols):
            ax = fig.add_subplot(len(names), cols, r * cols + c + 1, projection="3d")
            frame = joints[int(c * (len(joints) - 1) / (cols - 1))]
            for child in range(1, topo.NUM_JOINTS):
                parent = topo.PARENTS[child]
                color = "tab:red" if child in topo.LEFT_JOINTS else "tab:blue" if child in topo.RIGHT_JOINTS else "k"
                ax.plot(*[frame[[parent, child], a] for a in (0, 2, 1)], color=color, lw=1)
            centre = frame[0]
            ax.set_xlim(centre[0] - 0.9, centre[0] + 0.9)
            ax.set_ylim(centre[2] - 0.9, centre[2] + 0.9)
            ax.set_zlim(0, 1.8)
            ax.set_axis_off()
            if c == 0:
                ax.set_title(name, fontsize=8, loc="left")
    fig.tight_layout()
    path = ctx.path("figures", "families.png")
    with io.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=60, format="png")
    plt.close(fig)
    return {"families_png": str(path)}


STAGES: list[tuple[str, Callable[[DemoContext], dict]]] = [
    ("dataset", stage_dataset),
    ("codec", stage_codec),
    ("figures", stage_figures),
]


def write_summary(ctx: DemoContext, timings: dict) -> Path:
    lines = ["# bmocap demo", "", f"Output folder: `{ctx.out}`  ", f"Mode: {'quick' if ctx.quick else 'full'}, seed {ctx.seed}", ""]
    for name, result in ctx.results.items():
        lines.append(f"## {name} ({timings[name]:.1f} s)")
        lines.append("")
        lines.append("```")
        lines.append(json.dumps(result, indent=2, default=str))
        lines.append("```")
        lines.append("")
    path = ctx.out / "summary.md"
    io.write_text(path, "\n".join(lines))
    io.write_json(ctx.out / "summary.json", {"results": ctx.results, "seconds": timings})
    return path


def run_demo(out: Path, quick: bool, seed: int = 0, data: Path | None = None) -> DemoContext:
    ctx = DemoContext(out=out, quick=quick, seed=seed, data=data, shared=_find_shared_samples())
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    print(f"bmocap demo: writing to {out.resolve()}")
    for name, stage in STAGES:
        t0 = time.perf_counter()
        print(f"== {name}")
        ctx.results[name] = stage(ctx)
        timings[name] = time.perf_counter() - t0
        print(f"   {json.dumps(ctx.results[name], default=str)[:400]}")
    path = write_summary(ctx, timings)
    print(f"summary: {path}")
    return ctx


def register(sub: argparse._SubParsersAction) -> None:
    demo = sub.add_parser("demo", help="run the whole pipeline on the embedded dataset")
    demo.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default ./{DEFAULT_OUT})")
    demo.add_argument("--quick", action="store_true", help="the about-a-minute version")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--data", type=Path, default=None, help="a real HumanML3D folder instead of the embedded data")
    demo.set_defaults(func=lambda a: (run_demo(a.out, a.quick, a.seed, a.data), 0)[1])
