"""The demo pipeline (`bmocap demo`): every stage that exists, on the embedded dataset.

Each stage is a function `(ctx) -> dict` that writes its outputs under the demo folder and
returns the numbers for the summary; `summary.md` and `summary.json` collect them. `--quick` is
the about-a-minute form the tests run; the full form stays under ten minutes on 2 CPU cores.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bmocap_jax import fileio
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import toy
from bmocap_jax.features import humanml3d as codec

DEFAULT_OUT = Path("bmocap_demo")


@dataclasses.dataclass
class DemoContext:
    out: Path
    quick: bool
    seed: int
    data: Path | None = None  # a real HumanML3D folder to use instead of the embedded dataset
    shared: Path | None = None  # the shared real samples, when present
    inputs: dict = dataclasses.field(default_factory=dict)  # find_inputs: what was found
    evaluator: Path | None = None  # a trained evaluator, once the evaluator stage has run
    synthetic: Path | None = None  # the synthetic dataset, once synthesis has run
    text_features: Path | None = None  # the hashed text-feature cache, once made
    trajectory: Path | None = None  # the trajectory model, once trained
    prior: object = None  # the pose prior used
    coverage_markdown: str = ""
    results: dict = dataclasses.field(default_factory=dict)

    def path(self, *parts: str) -> Path:
        p = self.out.joinpath(*parts)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p


SHARED_ENV = "BMOCAP_SHARED_DATA"
SAMPLES_HINT = (
    "put HumanML3D clips 000000 and 012314 (new_joints/, new_joint_vecs/, Mean.npy, Std.npy; "
    "from EricGuo5513/HumanML3D) in SHARED/humanml3d_samples, with SHARED = ../shared/data "
    f"beside the checkout or ${SHARED_ENV}"
)
PRIOR_HINT = (
    "put jointAngleModel_v2.mat and staticPose.mat (Akhter & Black, CVPR 2015; the authors' "
    "release) in SHARED/pose_prior, or in a folder named by $BMOCAP_POSE_PRIOR_DIR"
)


def _find_shared_samples() -> Path | None:
    import os

    env = os.environ.get(SHARED_ENV)
    candidates = [Path(env)] if env else []
    here = Path(__file__).resolve()
    candidates += [p.parent / "shared" / "data" for p in here.parents]
    for c in candidates:
        if (c / "humanml3d_samples" / "new_joint_vecs").is_dir():
            return c
    return None


def find_inputs(shared: Path | None) -> dict:
    """Which real inputs the demo found: the HumanML3D samples and the Akhter & Black prior,
    each with where it is (or None) and, when absent, what that changes and how to supply it."""
    import os

    from bmocap_jax.stages import pose_prior

    samples = None if shared is None else shared / "humanml3d_samples"
    prior_dir, prior_from = None, None
    candidates = []
    if shared is not None:
        candidates.append((shared / "pose_prior", "the shared data"))
    if os.environ.get(pose_prior.ENV_VAR):
        candidates.append((Path(os.environ[pose_prior.ENV_VAR]), f"${pose_prior.ENV_VAR}"))
    for folder, source in candidates:
        files = (folder / pose_prior.MODEL_FILE, folder / pose_prior.STATIC_FILE)
        if all(f.is_file() for f in files):
            prior_dir, prior_from = folder, source
            break
    return {
        "humanml3d_samples": {
            "found": samples is not None and samples.is_dir(),
            "path": None if samples is None else str(samples),
            "without": "no codec round trip on real HumanML3D clips and no prior check of real "
            "frames (those rows are left out)",
            "how": SAMPLES_HINT,
        },
        "pose_prior": {
            "found": prior_dir is not None,
            "path": None if prior_dir is None else str(prior_dir),
            "source": prior_from,
            "without": "the built-in coarse cone prior replaces the Akhter & Black model: the "
            "synthesis retention, the coverage table and the synthetic data the second "
            "tokenizer learns from are NOT the paper's pipeline",
            "how": PRIOR_HINT,
        },
    }


def describe_inputs(inputs: dict) -> list[str]:
    """One line per input: found where, or missing, what that changes and how to supply it."""
    names = {"humanml3d_samples": "HumanML3D samples", "pose_prior": "Akhter & Black pose prior"}
    lines = []
    for key, name in names.items():
        entry = inputs[key]
        if entry["found"]:
            lines.append(f"- {name}: found ({entry['path']})")
        else:
            lines.append(f"- {name}: **missing**. Without it: {entry['without']}. "
                         f"To supply it: {entry['how']}.")
    return lines


# --------------------------------------------------------------------------------------------
# Stages


def stage_dataset(ctx: DemoContext) -> dict:
    """Generate the embedded dataset (or describe the given real one)."""
    if ctx.data is not None:
        result = layout.load_split(ctx.data, "all")
        return {
            "dataset": str(ctx.data),
            "clips": len(result.clips),
            "problems": len(result.problems),
        }
    clips = _sizes(ctx)["clips"]
    root = ctx.out / "toy_data"
    summary = toy.write_toy_dataset(root, clips=clips, seed=ctx.seed, progress=True)
    ctx.data = root
    return {"dataset": str(root), "clips": summary["clips"], "frames": summary["frames"],
            "families": len(summary["families"]), "splits": summary["splits"]}


def _pad_to(arr: np.ndarray, n: int) -> np.ndarray:
    """Repeat the last row up to n rows: one padded shape, one compiled codec for all clips."""
    return np.concatenate([arr, np.repeat(arr[-1:], n - arr.shape[0], axis=0)])


def stage_codec(ctx: DemoContext) -> dict:
    """Round trips of the 263-dim codec on the real samples and the dataset."""
    n = toy.MAX_FRAMES
    out = {}
    if ctx.shared is not None:
        samples = ctx.shared / "humanml3d_samples"
        loaded = layout.load_clips(samples, ["000000", "012314"], joints=True)
        for clip in loaded.clips:
            t = clip.num_frames
            decoded = np.asarray(codec.decode(_pad_to(clip.features, n)))[:t]
            full = np.asarray(codec.restore_dropped_frame(clip.joints, clip.features))
            feats = np.asarray(codec.encode(_pad_to(full, n), length=t + 1))[:t]
            out[f"real_{clip.id}"] = {"decode_error_m": float(np.abs(decoded - clip.joints).max()),
                                      "reencode_error": float(np.abs(feats - clip.features).max())}
    # corrected mode on the dataset: FK of the rot6d slice agrees with the ric slice
    result = layout.load_split(ctx.data, "test", joints=True)
    errs = []
    for clip in result.clips[:4]:
        t = clip.num_frames
        feats = codec.encode(_pad_to(clip.joints, n), mode="corrected", length=t)
        fk = np.asarray(codec.decode_rotations(feats, mode="corrected"))[: t - 1]
        ric = np.asarray(codec.decode(feats))[: t - 1]
        errs.append(float(np.abs(fk - ric).max()))
    out["corrected_mode_fk_vs_ric_m"] = max(errs) if errs else None
    return out


def stage_figures(ctx: DemoContext) -> dict:
    """A contact sheet of one clip per family (PNG)."""
    from bmocap_jax.viz.render import contact_sheet

    result = layout.load_split(ctx.data, "all", joints=True)
    groups = layout.read_groups(ctx.data)
    seen: dict[str, np.ndarray] = {}
    for clip in result.clips:
        seen.setdefault(groups.get(clip.id, "clip"), clip.joints)
    fig = contact_sheet({name: seen[name] for name in sorted(seen)})
    path = ctx.path("figures", "families.png")
    with fileio.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return {"families_png": str(path)}


def stage_render(ctx: DemoContext) -> dict:
    """A GIF of one embedded clip next to a real one (when the shared samples are present)."""
    from bmocap_jax.viz.render import render_motions

    result = layout.load_split(ctx.data, "test", joints=True, captions=True)
    clip = result.clips[0]
    motions, titles = (
        [clip.joints],
        [f"{clip.id} ({layout.read_groups(ctx.data).get(clip.id, 'clip')})"],
    )
    if ctx.shared is not None:
        real = layout.load_clips(ctx.shared / "humanml3d_samples", ["012314"], joints=True).clips
        if real:
            motions.append(real[0].joints)
            titles.append("HumanML3D 012314 (real)")
    path = ctx.path("figures", "clips.gif")
    render_motions(
        motions,
        path,
        titles=titles,
        caption=clip.captions[0].text if clip.captions else None,
        stride=2 if ctx.quick else 1,
        dpi=60,
    )
    return {"gif": str(path), "panels": len(motions)}


def _sizes(ctx: DemoContext) -> dict:
    if ctx.quick:
        # small models: the quick run shows every stage working, not what they reach
        return {
            "tokenizer_steps": 20,
            "evaluator": None,
            "trajectory_steps": 20,
            "multiplier": 0.5,
            "generations": 3,
            "clips": 28,
            "generator": {"steps": 12, "repeats": 0, "prefix_frames": 16, "overrides": [
                "model.embed_dim=32", "model.num_layers=1", "model.n_head=2",
                "data.batch_size=8",
            ]},
            "tokenizer_overrides": [
                "model.width=32",
                "model.code_dim=32",
                "model.num_codes=128",
                "model.depth=1",
                "data.batch_size=8",
            ],
            "trajectory_overrides": [
                "model.width=32",
                "model.depth=1",
                "model.mlp_dim=64",
                "model.head_hidden=32",
                "data.batch_size=8",
            ],
        }
    return {
        "tokenizer_steps": 1200,
        "evaluator": ("150", "500"),
        "trajectory_steps": 800,
        "multiplier": 2.0,
        "generations": 11,
        "clips": 280,
        "generator": {"steps": 900, "repeats": 5, "prefix_frames": 40, "overrides": []},
        "tokenizer_overrides": [],
        "trajectory_overrides": [],
    }


def _prior(ctx: DemoContext):
    """The Akhter & Black prior find_inputs located; else the fallback, said loudly (the start
    of the run and the summary's Inputs section say it too)."""
    from bmocap_jax.stages import pose_prior

    entry = ctx.inputs["pose_prior"]
    if entry["found"]:
        return pose_prior.load_pose_prior(entry["path"])
    print("   WARNING: the Akhter & Black prior was not found; the built-in coarse cone prior is "
          "used instead, so the synthesis numbers are not the pipeline's (see Inputs above)")
    return pose_prior.fallback_prior()


def stage_prior(ctx: DemoContext) -> dict:
    """The pose prior on real motion: the share of frames whose 13 limb bones are all valid."""
    from bmocap_jax.synthesis import prior as prior_lib

    prior = _prior(ctx)
    ctx.prior = prior
    out = {"prior": prior.name}
    sources = []
    if ctx.shared is not None:
        for clip in layout.load_clips(
            ctx.shared / "humanml3d_samples", ["000000", "012314"], features=False, joints=True
        ).clips:
            sources.append((f"real {clip.id}", clip.joints))
    embedded = layout.load_split(ctx.data, "train", features=False, joints=True).clips
    sources.append(("embedded train", np.concatenate([c.joints for c in embedded])))
    for name, joints in sources:
        flags = np.asarray(prior_lib.check_humanml22(prior, joints))
        score = flags.sum(-1)
        out[name] = {"frames": int(len(score)), "all_13_valid": float((score == 13).mean()),
                     "per_bone_valid": np.round(flags.mean(0), 3).tolist()}
    return out


def stage_trajectory(ctx: DemoContext) -> dict:
    """The root-trajectory model, trained on the dataset, vs the zero-velocity baseline."""
    from bmocap_jax.configs import trajectory as trajectory_config
    from bmocap_jax.stages import trajectory as driver

    sizes = _sizes(ctx)
    steps = sizes["trajectory_steps"]
    cfg = trajectory_config.get_config(
        "cpu_small",
        [
            f"run.steps={steps}",
            f"run.checkpoint_every={steps}",
            f"run.seed={ctx.seed}",
            *sizes["trajectory_overrides"],
        ],
    )
    workdir = ctx.out / "trajectory"
    driver.train(cfg, workdir, ctx.data, progress=True)
    ctx.trajectory = workdir
    result = driver.evaluate(driver.load_trajectory_model(workdir), ctx.data, "test")
    fileio.write_text(ctx.path("trajectory_eval.md"), driver.markdown_table(result))
    return {"workdir": str(workdir), "steps": steps, "clips": result["clips"],
            "model": result["model"], "zero_velocity": result["zero_velocity"]}


def stage_synthesis(ctx: DemoContext) -> dict:
    """Evolution -> prior filter -> SLERP motions -> trajectory -> a synthetic dataset."""
    import dataclasses as dc

    from bmocap_jax.stages import synth
    from bmocap_jax.synthesis.pipeline import SynthesisParams

    sizes = _sizes(ctx)
    base = synth.SynthConfig()
    cfg = dc.replace(base, seed=111, synthesis=SynthesisParams(multiplier=sizes["multiplier"]),
                     evolution=dc.replace(base.evolution, generations=sizes["generations"]))
    out = ctx.out / "synthetic"
    summary = synth.synthesize_dataset(
        ctx.data, out, cfg, ctx.prior, getattr(ctx, "trajectory", None)
    )
    ctx.synthetic = out
    keep = (
        "motions",
        "frames",
        "source_clips",
        "source_frames",
        "multiplier_achieved",
        "retention",
        "growth_per_generation",
    )
    physics = summary.get("physics", {})
    return {
        "dataset": str(out),
        "generations": sizes["generations"],
        "height": cfg.synthesis.height,
        "group_clips": cfg.synthesis.group_clips,
        **{k: summary[k] for k in keep},
        "physics": {k: physics[k] for k in ("table", "markdown") if k in physics},
    }


def stage_coverage(ctx: DemoContext) -> dict:
    """Per-bone direction coverage of the synthetic set against the real (embedded) one."""
    from bmocap_jax.stages.coverage import load_joint_set
    from bmocap_jax.synthesis import coverage as cov

    real, _ = load_joint_set(ctx.data)
    syn, _ = load_joint_set(ctx.synthetic)
    spec = ctx.prior.frame_spec
    real_h, syn_h = cov.bone_histograms(real, spec), cov.bone_histograms(syn, spec)
    table = cov.coverage_table(real_h, syn_h)
    fileio.write_text(ctx.path("coverage", "coverage.md"), cov.format_markdown(table))
    fileio.write_text(ctx.path("coverage", "coverage.csv"), cov.format_csv(table))
    figures = []
    for bone in cov.DEFAULT_FIGURE_BONES:
        fig = cov.density_figure(
            real_h, syn_h, bone, labels=("Real (embedded dataset)", "Synthetic")
        )
        path = ctx.path("coverage", bone.replace("->", "_to_") + ".png")
        with fileio.atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=90)
        figures.append(str(path))
    m = table.mean
    ctx.coverage_markdown = cov.format_markdown(table)
    return {"mean_js": m["js"], "mean_tv": m["tv"], "mean_expansion": m["expansion"],
            "bones_expanded": int((table.expansion > 0).sum()), "bones": len(table.bones),
            "table": str(ctx.out / "coverage" / "coverage.md"), "figures": figures}


def stage_render_synthetic(ctx: DemoContext) -> dict:
    """A GIF of synthetic motions (what the tokenizer sees beyond the real data)."""
    from bmocap_jax.viz.render import render_motions

    ids = layout.read_split(ctx.synthetic, "all")
    chosen = ids[:: max(1, len(ids) // 3)][:3]
    motions = [layout.load_joints(ctx.synthetic, i) for i in chosen]
    path = ctx.path("figures", "synthetic.gif")
    render_motions(
        motions,
        path,
        titles=chosen,
        caption="synthetic motions (evolved poses, SLERP, recovered root)",
        stride=2 if ctx.quick else 1,
        dpi=60,
    )
    return {"gif": str(path), "clips": chosen}


def stage_evaluator(ctx: DemoContext) -> dict:
    """A small text-motion evaluator trained on the dataset (for FID and R-precision)."""
    sizes = _sizes(ctx)["evaluator"]
    if sizes is None:
        return {"skipped": "quick mode"}
    from bmocap_jax.configs import evaluator as evaluator_config
    from bmocap_jax.stages.evaluator import train_evaluator

    movement, contrastive = sizes
    cfg = evaluator_config.apply_overrides(
        evaluator_config.get_config("cpu_small"),
        [f"movement_steps={movement}", f"steps={contrastive}"],
    )
    workdir = ctx.out / "evaluator"
    train_evaluator(ctx.data, workdir, cfg, seed=ctx.seed, progress=True)
    ctx.evaluator = workdir
    return {
        "workdir": str(workdir),
        "movement_steps": int(movement),
        "contrastive_steps": int(contrastive),
    }


def _train_tokenizer(ctx: DemoContext, name: str, synthetic: Path | None, ratio: str) -> dict:
    from bmocap_jax.configs import tokenizer as tokenizer_config
    from bmocap_jax.stages import tokenizer as driver

    sizes = _sizes(ctx)
    steps = sizes["tokenizer_steps"]
    cfg = tokenizer_config.get_config(
        "cpu_small",
        [
            f"run.steps={steps}",
            f"data.ratio={ratio}",
            f"run.seed={ctx.seed}",
            f"run.checkpoint_every={steps}",
            "run.log_every=20",
            *sizes["tokenizer_overrides"],
        ],
    )
    workdir = ctx.out / "tokenizers" / name
    driver.train(cfg, workdir, ctx.data, synthetic, progress=True)
    tokenizer = driver.load_tokenizer(workdir)
    from bmocap_jax.evaluation.reconstruction import ERROR_NAMES

    out = {"workdir": str(workdir), "steps": steps, "ratio": ratio,
           "normalization": fileio.read_json(workdir / "run.json")["normalization"]}
    keys = (*ERROR_NAMES, "mpjpe_mm", "utilization", "perplexity", "clips")
    for split in ("test", "ood"):
        result = driver.evaluate(tokenizer, ctx.data, split)
        out[split] = {k: result[k] for k in keys}
        crops = driver.evaluate(tokenizer, ctx.data, split, crops="eval", seed=ctx.seed)
        out[f"{split}_eval_crops"] = {k: crops[k] for k in keys}
    evaluator = getattr(ctx, "evaluator", None)
    if evaluator is not None:
        fid = driver.reconstruction_fid(
            tokenizer, evaluator, ctx.data, "test", seed=ctx.seed, repeats=5, crops="eval"
        )
        out["test"]["fid"] = fid["fid"]
        out["test"]["r_precision_top1"] = fid["r_precision_top1"]
        out["test"]["r_precision_top1_real"] = fid["r_precision_top1_real"]
    return out


def stage_tokenizer_real(ctx: DemoContext) -> dict:
    """A tokenizer trained on real (embedded) data only: MPJPE in and out of distribution."""
    return _train_tokenizer(ctx, "real_only", None, "1:0")


def stage_tokenizer_mixed(ctx: DemoContext) -> dict:
    """The same tokenizer trained on real + synthetic windows (1:2, the paper's final ratio)."""
    return _train_tokenizer(ctx, "real_plus_synthetic", ctx.synthetic, "1:2")


def _metric(entry: dict | None) -> dict | None:
    return None if entry is None else {"mean": entry["mean"], "ci95": entry["ci95"]}


def _train_generator(ctx: DemoContext, name: str) -> dict:
    """Re-tokenize the train split with tokenizer `name`, train a small generator on those
    tokens (best-FID validation on the val split when the evaluator exists), then the
    generation benchmark on the test split, one sample and one continuation of a test clip."""
    from bmocap_jax.configs import generator as generator_config
    from bmocap_jax.generator.text import HashedTextEncoder
    from bmocap_jax.stages import continuation, generate, text_features
    from bmocap_jax.stages import generator as driver
    from bmocap_jax.stages import tokenizer as tokenizer_stage

    sizes = _sizes(ctx)["generator"]
    encoder = HashedTextEncoder()
    if ctx.text_features is None:
        ctx.text_features = ctx.out / "text_features"
        text_features.write_text_features(ctx.data, ctx.text_features, encoder, progress=False)
    tokenizer = tokenizer_stage.load_tokenizer(ctx.out / "tokenizers" / name)
    folder = ctx.out / "generators" / name
    tokens = tokenizer_stage.tokenize_dataset(
        tokenizer, ctx.data, folder / "tokens", seed=ctx.seed, progress=False
    )
    steps = sizes["steps"]
    cfg = generator_config.get_config("cpu_small", [
        f"model.num_codes={tokenizer.num_codes}", f"run.steps={steps}", f"run.seed={ctx.seed}",
        f"run.checkpoint_every={steps}", f"run.eval_every={max(steps // 3, 1)}",
        f"optim.milestones=[{int(steps * 0.8)}]", *sizes["overrides"],
    ])
    evaluator = None
    validate = None
    if ctx.evaluator is not None:
        from bmocap_jax.interop.t2m_evaluator import load_evaluator

        evaluator = load_evaluator(ctx.evaluator)
        validate = generate.fid_validation(
            tokenizer, encoder, evaluator, ctx.data, "val", batch_size=8, seed=ctx.seed
        )
    run = driver.train(cfg, folder / "workdir", folder / "tokens", ctx.text_features,
                       validate=validate, progress=True)
    checkpoint = "best_fid" if validate is not None else "latest"
    generator = generate.load_generator_source(folder / "workdir", checkpoint=checkpoint)
    out = {
        "tokenizer": name, "clips_tokenized": tokens.get("clips"), "steps": steps,
        "checkpoint": generator.meta["checkpoint"], "train_loss": run["last"].get("loss"),
        "train_accuracy": run["last"].get("accuracy"),
    }
    if evaluator is not None and sizes["repeats"]:
        res = generate.evaluate_generator(
            generator, tokenizer, encoder, evaluator, ctx.data, "test",
            repeats=sizes["repeats"], seed=ctx.seed,
        )
        keys = ("fid", "r_precision_top1", "r_precision_top3", "mm_dist", "diversity")
        out["test"] = {k: _metric(res["pred"].get(k)) for k in keys}
        out["real"] = {k: _metric(res["gt"].get(k)) for k in keys if k != "fid"}
    test = layout.load_split(ctx.data, "test", captions=True, min_frames=48).clips
    clip = next(c for c in test if c.captions)
    sample = generate.generate(
        generator, tokenizer, encoder, [clip.captions[0].text], 1, ctx.seed, False,
        folder / "samples", bvh_files=False, gifs=not ctx.quick, gif_stride=2, overwrite=True,
    )
    out["sample"] = {"prompt": clip.captions[0].text, "frames": sample["samples"][0]["frames"]}
    cont = continuation.continue_motion(
        generator, tokenizer, encoder, ctx.data / layout.FEATURES_DIR / f"{clip.id}.npy",
        sizes["prefix_frames"], n=1, seed=ctx.seed, out=folder / "continued",
        bvh_files=False, gifs=not ctx.quick, gif_stride=2, overwrite=True,
    )
    out["continuation"] = {
        "clip": clip.id, "prefix_frames": cont["prefix_frames"],
        "new_frames": cont["samples"][0]["new_frames"],
        "seam_jump_m_s": cont["samples"][0]["seam_jump_m_s"],
        "real_seam_jump_m_s": cont["real_seam_jump_m_s"],
    }
    return out


def stage_generator_real(ctx: DemoContext) -> dict:
    """A generator trained on the real-only tokenizer's tokens."""
    return _train_generator(ctx, "real_only")


def stage_generator_mixed(ctx: DemoContext) -> dict:
    """The same generator on the real + synthetic tokenizer's tokens (the paper's comparison)."""
    return _train_generator(ctx, "real_plus_synthetic")


STAGES: list[tuple[str, Callable[[DemoContext], dict]]] = [
    ("dataset", stage_dataset),
    ("codec", stage_codec),
    ("figures", stage_figures),
    ("render", stage_render),
    ("prior", stage_prior),
    ("trajectory", stage_trajectory),
    ("synthesis", stage_synthesis),
    ("coverage", stage_coverage),
    ("render_synthetic", stage_render_synthetic),
    ("evaluator", stage_evaluator),
    ("tokenizer_real_only", stage_tokenizer_real),
    ("tokenizer_real_plus_synthetic", stage_tokenizer_mixed),
    ("generator_real_only", stage_generator_real),
    ("generator_real_plus_synthetic", stage_generator_mixed),
]


def _fmt(value, digits: int = 3) -> str:
    if isinstance(value, float):
        return f"{value:.{digits}g}" if abs(value) < 1e4 else f"{value:,.0f}"
    return str(value)


def _summary_tables(ctx: DemoContext) -> list[str]:
    r = ctx.results
    lines: list[str] = []
    if ctx.inputs:
        lines += ["## Inputs", ""] + describe_inputs(ctx.inputs) + [""]
    if "dataset" in r:
        d = r["dataset"]
        lines += [
            "## Dataset",
            "",
            f"{d.get('clips')} clips, {d.get('frames', '?')} frames, {d.get('families', '?')} "
            f"families; splits {d.get('splits')} ({d['dataset']})",
            "",
        ]
    if "codec" in r:
        lines += [
            "## 263-dim codec on real HumanML3D clips",
            "",
            "| clip | decode error (m) | re-encode error |",
            "|---|---:|---:|",
        ]
        for k, v in r["codec"].items():
            if k.startswith("real_"):
                lines.append(f"| {k[5:]} | {v['decode_error_m']:.1e} | {v['reencode_error']:.1e} |")
        if not any(k.startswith("real_") for k in r["codec"]):
            lines.append("| (none: the HumanML3D samples are missing, see Inputs) | - | - |")
        lines += [
            "",
            "corrected mode, FK of rot6d vs ric: "
            f"{_fmt(r['codec'].get('corrected_mode_fk_vs_ric_m'))} m",
            "",
        ]
    if "prior" in r:
        lines += [f"## Pose prior ({r['prior']['prior']}): frames with all 13 limb bones valid", "",
                  "| frames of | count | 13/13 valid |", "|---|---:|---:|"]
        for k, v in r["prior"].items():
            if isinstance(v, dict):
                lines.append(f"| {k} | {v['frames']} | {v['all_13_valid']:.1%} |")
        lines.append("")
    if "trajectory" in r:
        t = r["trajectory"]
        lines += [
            f"## Trajectory recovery (held-out clips, {t['clips']} clips)",
            "",
            "| | position error (m) | heading error (deg) | height error (m) |",
            "|---|---:|---:|---:|",
        ]
        for side in ("model", "zero_velocity"):
            e = t[side]
            lines.append(
                f"| {side} | {e['position_error_m']:.3f} | {e['heading_error_deg']:.2f} | "
                f"{e['height_error_m']:.4f} |"
            )
        lines.append("")
    if "synthesis" in r:
        s = r["synthesis"]
        lines += [
            "## Synthetic motion",
            "",
            f"{s['motions']} motions, {s['frames']} frames from {s['source_clips']} source "
            f"clips ({s['multiplier_achieved']:.2f}x their frames); "
            f"{s['generations']} generations, prior retention "
            f"{s['retention']:.1%}, growth per generation {s['growth_per_generation']}; "
            f"largefiles groups of {s.get('group_clips', 1)} clips, root height: "
            f"{s.get('height', 'fixed')}",
            "",
        ]
        if s.get("physics", {}).get("markdown"):
            lines += ["Physical plausibility, synthetic vs the real source clips "
                      "(target: synthetic within 1.5x of real):", "",
                      s["physics"]["markdown"], ""]
    if ctx.coverage_markdown:
        lines += ["## Per-bone coverage, synthetic vs real", "", ctx.coverage_markdown, ""]
    toks = [(k, v) for k, v in r.items() if k.startswith("tokenizer_")]
    if toks:
        lines += _tokenizer_tables(toks)
    lines += _generator_table(r)
    figs = sorted(
        str(p.relative_to(ctx.out)) for p in ctx.out.rglob("*") if p.suffix in (".png", ".gif")
    )
    lines += ["## Figures", ""] + [f"- `{f}`" for f in figs] + [""]
    return lines


def _normalization_label(record: dict) -> str:
    if record.get("mode") == "dataset":
        return "dataset Mean/Std"
    if record.get("source") == "meta files":
        return "T2M-GPT meta files"
    return f"T2M-GPT rule (root, contacts std / {record.get('feat_bias', 5):g})"


def _tokenizer_tables(toks: list[tuple[str, dict]]) -> list[str]:
    lines = [
        "## Tokenizers: real only vs real + synthetic",
        "",
        "Reconstruction errors in mm (docs/tokenizer.md, \"MPJPE\"): global (the paper's "
        "number; root drift over a clip counts), root-aligned (the pose alone), with the true "
        "root channels (the body on the true trajectory) and the root's final displacement; "
        "whole clips and T2M-GPT's evaluation crops (each crop reconstructed on its own). "
        "Held-out families never appear in training.",
        "",
        "| tokenizer | ratio | split | global | root-aligned | true root | root FDE | "
        "global, eval crops | root-aligned, eval crops |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, v in toks:
        for split, label in (("test", "test"), ("ood", "held-out")):
            e, c = v[split], v.get(f"{split}_eval_crops", {})
            lines.append(
                f"| {name[10:]} | {v['ratio']} | {label} | {e['mpjpe_global_mm']:.1f} | "
                f"{e['mpjpe_root_aligned_mm']:.1f} | {e['mpjpe_true_root_mm']:.1f} | "
                f"{e['root_fde_mm']:.1f} | {_fmt(c.get('mpjpe_global_mm', '-'), 4)} | "
                f"{_fmt(c.get('mpjpe_root_aligned_mm', '-'), 3)} |"
            )
    lines += [
        "",
        "| tokenizer | normalisation | utilisation test | perplexity test | "
        "reconstruction FID test (eval crops) | R-precision top-1 test |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for name, v in toks:
        te = v["test"]
        lines.append(
            f"| {name[10:]} | {_normalization_label(v.get('normalization', {}))} | "
            f"{te['utilization']:.1%} | {te['perplexity']:.1f} | {_fmt(te.get('fid', '-'))} | "
            f"{_fmt(te.get('r_precision_top1', '-'))} |"
        )
    return lines + [""]


def _ci(entry: dict | None) -> str:
    if not entry:
        return "-"
    return f"{entry['mean']:.3f} ± {entry['ci95']:.3f}"


def _generator_table(r: dict) -> list[str]:
    gens = [(k[10:], v) for k, v in r.items() if k.startswith("generator_")]
    if not gens:
        return []
    lines = [
        "## Generators: fine-tuned on each tokenizer's tokens",
        "",
        "Text-to-motion on the test split (T2M-GPT's protocol: categorical samples, new each "
        "repeat; mean ± 95% interval), and one continuation of a test clip: the joint velocity "
        "jump at the seam against the real clip's at that frame.",
        "",
        "| tokens of | checkpoint | FID | R-precision top-1 | top-3 | MM-Dist | Diversity | "
        "seam jump (m/s) | real jump (m/s) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    real = None
    for name, v in gens:
        t, c = v.get("test", {}), v["continuation"]
        real = v.get("real") or real
        lines.append(
            f"| {name} | {v['checkpoint']} | {_ci(t.get('fid'))} | "
            f"{_ci(t.get('r_precision_top1'))} | {_ci(t.get('r_precision_top3'))} | "
            f"{_ci(t.get('mm_dist'))} | {_ci(t.get('diversity'))} | "
            f"{_fmt(c['seam_jump_m_s'])} | {_fmt(c['real_seam_jump_m_s'])} |"
        )
    if real:
        lines.append(
            f"| real motion | - | - | {_ci(real.get('r_precision_top1'))} | "
            f"{_ci(real.get('r_precision_top3'))} | {_ci(real.get('mm_dist'))} | "
            f"{_ci(real.get('diversity'))} | - | - |"
        )
    if not any("test" in v for _, v in gens):
        lines += ["", "(quick mode trains no evaluator: no generation metrics, only the "
                  "pipeline running end to end)"]
    return lines + [""]


def write_summary(ctx: DemoContext, timings: dict) -> Path:
    lines = [
        "# bmocap demo",
        "",
        f"Output folder: `{ctx.out}`  ",
        f"Mode: {'quick' if ctx.quick else 'full'}, seed {ctx.seed}, "
        f"total {sum(timings.values()):.0f} s",
        "",
    ]
    lines += _summary_tables(ctx)
    lines += ["## The paper's tables", "",
              "`bmocap experiment run experiments/*.py --scale cpu --workdir "
              "runs/experiments_cpu` runs every table and figure of the paper on the embedded "
              "dataset, and `bmocap experiment report` sets the paper's numbers beside ours "
              "(README, \"Experiments\").", ""]
    lines += ["## Stage times", "", "| stage | seconds |", "|---|---:|"] + [
        f"| {k} | {v:.1f} |" for k, v in timings.items()
    ]
    path = ctx.out / "summary.md"
    fileio.write_text(path, "\n".join(lines) + "\n")
    fileio.write_json(ctx.out / "summary.json", {"results": ctx.results, "seconds": timings})
    return path


def run_demo(
    out: Path, quick: bool, seed: int = 0, data: Path | None = None, shared: bool = True
) -> DemoContext:
    """Run every stage; `shared=False` ignores the shared real data (a fresh machine's run)."""
    if data is not None:
        layout.read_split(data, "all")  # a wrong --data stops here, before OUT is made
    found = _find_shared_samples() if shared else None
    ctx = DemoContext(out=out, quick=quick, seed=seed, data=data, shared=found)
    ctx.inputs = find_inputs(found)
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    print(f"bmocap demo: writing to {out.resolve()}")
    print("inputs:")
    for line in describe_inputs(ctx.inputs):
        print("  " + line.replace("**", ""))
    ctx.results["inputs"] = {k: {"found": v["found"], "path": v["path"]}
                             for k, v in ctx.inputs.items()}
    for name, stage in STAGES:
        t0 = time.perf_counter()
        print(f"== {name}")
        ctx.results[name] = stage(ctx)
        timings[name] = time.perf_counter() - t0
        print(f"   {json.dumps(ctx.results[name], default=str)[:400]}")
    path = write_summary(ctx, timings)
    print()
    print(path.read_text())
    print(f"summary: {path}")
    return ctx
