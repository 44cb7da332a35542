"""Experiments of the paper as cached jobs (`bmocap experiment run/report`).

A job is one unit of work (a dataset, a synthetic set, a trained tokenizer, an evaluation...)
named by its kind, its resolved parameters (configs, seed) and the jobs it reads; its folder is
WORKDIR/jobs/KIND-HASH, HASH the sha256 of all three. A finished job has result.json (written
last, atomically) and is never run again; an interrupted one runs again in the same folder, where
the trainers resume from their checkpoints and synthesis from its finished shards. Experiments
that need the same tokenizer share its job. An experiment file (experiments/*.py) names its
members (`members(plan) -> {name: job}`), the paper's numbers and how results become table rows
(`rows`); `stages.experiment_report` writes the tables.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import shutil
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from bmocap_jax import fileio
from bmocap_jax.configs import base as config_base
from bmocap_jax.configs.experiment import SCALES, ScaleConfig
from bmocap_jax.errors import ConfigError, DataError

JOBS_DIR = "jobs"
RESULT = "result.json"
JOB_FILE = "job.json"
EXPERIMENT_FILE = "experiment.json"
REQUIRED = ("NAME", "ORDER", "TITLE", "PAPER", "TARGETS", "members", "rows")


@dataclasses.dataclass(frozen=True)
class Job:
    kind: str
    params_json: str  # canonical JSON of the resolved parameters
    inputs: tuple[tuple[str, Job], ...] = ()

    @property
    def params(self) -> dict:
        return json.loads(self.params_json)

    def input(self, name: str) -> Job | None:
        return dict(self.inputs).get(name)

    @functools.cached_property  # (frozen: computed once; a job's inputs never change)
    def key(self) -> str:
        text = json.dumps(
            {"kind": self.kind, "params": self.params,
             "inputs": {name: job.key for name, job in self.inputs}},
            sort_keys=True,
        )
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    @property
    def name(self) -> str:
        return f"{self.kind}-{self.key}"


def make_job(kind: str, params: Mapping[str, Any], **inputs: Job | None) -> Job:
    if kind not in KINDS:
        raise ConfigError(f"unknown job kind {kind!r}; kinds are {', '.join(sorted(KINDS))}")
    named = tuple(sorted((k, v) for k, v in inputs.items() if v is not None))
    return Job(kind, json.dumps(params, sort_keys=True, default=str), named)


@dataclasses.dataclass(frozen=True)
class Inputs:
    """What the command line gives an experiment; paper scale needs the real ones."""

    data: Path | None = None  # a HumanML3D folder (else the embedded dataset job)
    synthetic: Path | None = None  # a finished synthetic set (else the synthesis job)
    evaluator: Path | None = None  # an evaluator (a converted T2M one at paper scale)
    motionx: Path | None = None  # Motion-X++ in HumanML3D format, for the OOD tables
    t2mgpt_vq: Path | None = None  # T2M-GPT's VQ-VAE (.pth or converted folder)
    t2mgpt_transformer: Path | None = None  # T2M-GPT's transformer (.pth or converted folder)
    clip: Path | None = None  # CLIP ViT-B/32 weights, for the text features at paper scale
    prior_dir: Path | None = None


def _path(p: Path | None) -> str | None:
    return None if p is None else str(Path(p).resolve())


# --------------------------------------------------------------------------------------------
# The plan: the jobs of one scale, shared by every experiment


class Plan:
    """Job factory for one scale and one set of inputs. Experiment files call its methods;
    the same call gives the same job, so experiments share work."""

    def __init__(self, scale: ScaleConfig, inputs: Inputs = Inputs()):
        self.scale = scale
        self.inputs = inputs

    # -- data
    def dataset(self) -> Job:
        if self.inputs.data is not None:
            return make_job("dataset", {"path": _path(self.inputs.data)})
        if not self.scale.toy_clips:
            raise ConfigError(
                f"scale {self.scale.name!r} needs real data: give --data HUMANML3D_FOLDER"
            )
        return make_job("dataset", {"toy_clips": self.scale.toy_clips, "seed": self.scale.seed})

    def trajectory(self) -> Job:
        from bmocap_jax.configs import trajectory as tc

        cfg = tc.get_config(self.scale.trajectory_preset,
                            [*self.scale.trajectory, f"run.seed={self.scale.seed}"])
        return make_job("trajectory", {"config": config_base.to_dict(cfg)},
                        data=self.dataset())

    def synthetic(self) -> Job:
        if self.inputs.synthetic is not None:
            return make_job("synthetic", {"path": _path(self.inputs.synthetic)})
        s = self.scale
        params = {"multiplier": s.synthetic_multiplier, "generations": s.synthetic_generations,
                  "seed": 111 + s.seed, "prior": prior_name(self.inputs.prior_dir)}
        return make_job("synthetic", params, data=self.dataset(), trajectory=self.trajectory())

    def coverage(self) -> Job:
        return make_job("coverage", {}, data=self.dataset(), synthetic=self.synthetic())

    def evaluator(self) -> Job:
        if self.inputs.evaluator is not None:
            return make_job("evaluator", {"path": _path(self.inputs.evaluator)})
        if not self.scale.evaluator_preset:
            raise ConfigError(
                f"scale {self.scale.name!r} evaluates with T2M's pretrained evaluator: give "
                "--evaluator FOLDER (converted by 'bmocap import-t2mgpt')"
            )
        from bmocap_jax.configs import evaluator as ec

        cfg = ec.apply_overrides(ec.get_config(self.scale.evaluator_preset),
                                 list(self.scale.evaluator))
        return make_job("evaluator", {"config": config_base.to_dict(cfg),
                                      "seed": self.scale.seed}, data=self.dataset())

    # -- tokenizers
    def tokenizer(self, num_codes: int, ratio: str) -> Job:
        from bmocap_jax.configs import tokenizer as tc

        cfg = tc.get_config(self.scale.tokenizer_preset, [
            *self.scale.tokenizer, f"model.num_codes={num_codes}", f"data.ratio={ratio}",
            f"run.seed={self.scale.seed}",
        ])
        synthetic = None if ratio.split(":")[1].strip() == "0" else self.synthetic()
        return make_job("tokenizer", {"config": config_base.to_dict(cfg)},
                        data=self.dataset(), synthetic=synthetic)

    def baseline_tokenizer(self) -> Job:
        """T2M-GPT's tokenizer: its released VQ-VAE at paper scale, else the same recipe
        trained here on real data only (K = baseline_codes)."""
        if self.scale.pretrained:
            if self.inputs.t2mgpt_vq is None:
                raise ConfigError("paper scale compares with T2M-GPT's tokenizer: give "
                                  "--t2mgpt-vq net_last.pth (or its converted folder)")
            return make_job("tokenizer", {"pretrained": _path(self.inputs.t2mgpt_vq)})
        return self.tokenizer(self.scale.baseline_codes, "1:0")

    def ours_tokenizer(self, ratio: str | None = None) -> Job:
        return self.tokenizer(self.scale.ours_codes, ratio or self.scale.ours_ratio)

    def tokenizer_eval(self, tokenizer: Job) -> Job:
        """Reconstruction of the test split (MPJPE, code use; FID, R-precision, MM-Dist and
        Diversity on T2M-GPT's crops) and out of distribution: Motion-X++ per subset and paper
        group when --motionx is given, else the dataset's 'ood' split per family."""
        if self.inputs.motionx is not None:
            ood = {"motionx": _path(self.inputs.motionx), "fps": 20.0}
        elif self.inputs.data is not None:
            raise ConfigError("out-of-distribution errors on real data need --motionx "
                              "MOTIONX_FOLDER (only the embedded dataset has held-out families)")
        else:
            ood = {"split": "ood"}
        params = {"repeats": self.scale.repeats, "seed": self.scale.seed, "ood": ood}
        return make_job("tokenizer_eval", params, tokenizer=tokenizer, data=self.dataset(),
                        evaluator=self.evaluator())

    # -- generators
    def text_features(self) -> Job:
        kind = "clip" if self.scale.pretrained or self.inputs.clip is not None else "hashed"
        if kind == "clip" and self.inputs.clip is None:
            raise ConfigError("T2M-GPT's generator reads CLIP ViT-B/32 text features: give "
                              "--clip ViT-B-32.pt")
        return make_job("text_features", {"encoder": kind, "clip": _path(self.inputs.clip)},
                        data=self.dataset())

    def _generator_config(self, num_codes: int, steps: int | None) -> dict:
        from bmocap_jax.configs import generator as gc

        overrides = [*self.scale.generator, f"model.num_codes={num_codes}",
                     f"run.seed={self.scale.seed}"]
        if steps is not None:
            overrides += [f"run.steps={steps}", f"run.checkpoint_every={steps}",
                          f"run.eval_every={steps}", f"optim.milestones=[{int(steps * 0.8)}]"]
        return config_base.to_dict(gc.get_config(self.scale.generator_preset, overrides))

    def baseline_generator(self) -> Job:
        """T2M-GPT: its released transformer at paper scale, else trained here on the baseline
        tokenizer's tokens."""
        tokenizer = self.baseline_tokenizer()
        if self.scale.pretrained:
            if self.inputs.t2mgpt_transformer is None:
                raise ConfigError("paper scale starts from T2M-GPT's generator: give "
                                  "--t2mgpt-transformer net_best_fid.pth (or its folder)")
            params = {"pretrained": _path(self.inputs.t2mgpt_transformer)}
        else:
            params = {"config": self._generator_config(self.scale.baseline_codes, None)}
        return make_job("generator", params, tokenizer=tokenizer, data=self.dataset(),
                        text_features=self.text_features(), evaluator=self._validation())

    def ours_generator(self) -> Job:
        """The baseline generator fine-tuned on our tokenizer's tokens (the paper's recipe)."""
        params = {"config": self._generator_config(self.scale.ours_codes,
                                                   self.scale.finetune_steps)}
        return make_job("generator", params, tokenizer=self.ours_tokenizer(),
                        data=self.dataset(), text_features=self.text_features(),
                        init=self.baseline_generator(), evaluator=self._validation())

    def continued_generator(self) -> Job:
        """The control: the baseline generator trained as many more steps on its own tokens (a
        fine-tune's gain over this is the tokens', not the extra steps')."""
        params = {"config": self._generator_config(self.scale.baseline_codes,
                                                   self.scale.finetune_steps)}
        return make_job("generator", params, tokenizer=self.baseline_tokenizer(),
                        data=self.dataset(), text_features=self.text_features(),
                        init=self.baseline_generator(), evaluator=self._validation())

    def _validation(self) -> Job | None:
        """The evaluator a generator job keeps its best-FID checkpoint with (val split)."""
        return self.evaluator() if self.scale.validate_generator else None

    def generator_eval(self, generator: Job) -> Job:
        params = {"repeats": self.scale.repeats, "seed": self.scale.seed,
                  "mm_samples": self.scale.mm_samples}
        return make_job("generator_eval", params, generator=generator,
                        evaluator=self.evaluator())

    def continuation(self, generator: Job) -> Job:
        params = {"repeats": self.scale.repeats, "seed": self.scale.seed,
                  "prefix_frames": self.scale.prefix_frames}
        return make_job("continuation", params, generator=generator,
                        evaluator=self.evaluator())


INPUT_FLAGS = {
    "data": "--data HUMANML3D_FOLDER",
    "synthetic": "--synthetic SYNTH",
    "evaluator": "--evaluator T2M_EVALUATOR (converted by 'bmocap import-t2mgpt')",
    "motionx": "--motionx MOTIONX_FOLDER (the out-of-distribution set)",
    "t2mgpt_vq": "--t2mgpt-vq (T2M-GPT's VQ-VAE .pth or converted folder)",
    "t2mgpt_transformer": "--t2mgpt-transformer (T2M-GPT's transformer .pth or folder)",
    "clip": "--clip ViT-B-32.pt (T2M-GPT's text encoder)",
}


def check_inputs(modules, scale: ScaleConfig, inputs: Inputs) -> None:
    """Every command-line input the experiments cannot be planned without at this scale,
    all named in one ConfigError: plan, and on each refusal fill the flag it names with a
    placeholder and plan again."""
    probe, needs = inputs, []
    for _ in range(len(INPUT_FLAGS) + 1):
        try:
            for module in modules:
                module.members(Plan(scale, probe))
            break
        except ConfigError as err:
            field = next((f for f, flag in INPUT_FLAGS.items()
                          if flag.split()[0] in str(err) and getattr(probe, f) is None), None)
            if field is None:
                raise
            needs.append(INPUT_FLAGS[field])
            probe = dataclasses.replace(probe, **{field: Path(f"<{field}>")})
    if needs:
        raise ConfigError(f"at scale {scale.name!r} these experiments need: " + "; ".join(needs))


def prior_name(prior_dir: Path | None) -> str:
    """'akhter_black' when the Akhter & Black files are found (--prior-dir,
    $BMOCAP_POSE_PRIOR_DIR or the shared data), else 'fallback' (said loudly on use)."""
    return "akhter_black" if find_prior_dir(prior_dir) is not None else "fallback"


def find_prior_dir(prior_dir: Path | None) -> Path | None:
    """--prior-dir when given (checked), else where the demo finds the prior (the shared data
    or $BMOCAP_POSE_PRIOR_DIR), else None."""
    from bmocap_jax.stages import demo, pose_prior

    if prior_dir is not None:
        if not all((Path(prior_dir) / f).is_file()
                   for f in (pose_prior.MODEL_FILE, pose_prior.STATIC_FILE)):
            raise DataError(f"--prior-dir {prior_dir}: no {pose_prior.MODEL_FILE} and "
                            f"{pose_prior.STATIC_FILE} there")
        return Path(prior_dir)
    found = demo.find_inputs(demo._find_shared_samples())["pose_prior"]
    return Path(found["path"]) if found["found"] else None


# --------------------------------------------------------------------------------------------
# Running jobs


class Runner:
    """Runs jobs once under WORKDIR/jobs (inputs first), caching their results."""

    def __init__(self, workdir: str | Path, inputs: Inputs = Inputs(), progress: bool = True):
        self.workdir = Path(workdir)
        self.inputs = inputs
        self.progress = progress
        self.memo: dict[str, dict] = {}
        self.seconds: dict[str, float] = {}

    def folder(self, job: Job) -> Path:
        return self.workdir / JOBS_DIR / job.name

    def done(self, job: Job) -> bool:
        return (self.folder(job) / RESULT).is_file()

    def result(self, job: Job) -> dict:
        if job.name in self.memo:
            return self.memo[job.name]
        for _, dep in job.inputs:
            self.result(dep)
        folder = self.folder(job)
        if (folder / RESULT).is_file():
            out = fileio.read_json(folder / RESULT)
        else:
            folder.mkdir(parents=True, exist_ok=True)
            fileio.write_json(folder / JOB_FILE, {
                "kind": job.kind, "params": job.params,
                "inputs": {n: d.name for n, d in job.inputs},
            })
            state = "resuming" if any(p.name != JOB_FILE for p in folder.iterdir()) else "running"
            self.say(f"  {state} {job.name}")
            t0 = time.perf_counter()
            out = KINDS[job.kind](self, job, folder)
            self.seconds[job.name] = time.perf_counter() - t0
            fileio.write_json(folder / RESULT, out)
        self.memo[job.name] = out
        return out

    def say(self, text: str) -> None:
        if self.progress:
            print(text, flush=True)

    # -- where a job's products are
    def data_root(self, job: Job) -> Path:
        p = job.params
        return Path(p["path"]) if "path" in p else self.folder(job) / "data"

    def evaluator_root(self, job: Job) -> Path:
        p = job.params
        return Path(p["path"]) if "path" in p else self.folder(job)

    def tokenizer(self, job: Job):
        from bmocap_jax.stages import generate

        p = job.params
        return generate.load_tokenizer_source(p.get("pretrained") or self.folder(job))

    def generator(self, job: Job):
        from bmocap_jax.stages import generate

        p = job.params
        if "pretrained" in p:
            return generate.load_generator_source(p["pretrained"])
        workdir = self.folder(job) / "workdir"
        checkpoint = "best_fid" if (workdir / "best_fid").is_dir() else "latest"
        return generate.load_generator_source(workdir, checkpoint=checkpoint)

    def text_encoder(self, job: Job):
        from bmocap_jax.stages import text_features

        p = job.params
        return text_features.build_encoder(p["encoder"], p["clip"], 32)

    def prior(self):
        from bmocap_jax.stages import pose_prior

        folder = find_prior_dir(self.inputs.prior_dir)
        if folder is None:
            print("WARNING: the Akhter & Black prior was not found (--prior-dir, "
                  f"${pose_prior.ENV_VAR} or the shared data); the built-in coarse cone prior "
                  "is used, so the synthetic data is NOT the paper's pipeline", file=sys.stderr)
            return pose_prior.fallback_prior()
        return pose_prior.load_pose_prior(folder)


# --------------------------------------------------------------------------------------------
# Job kinds: (runner, job, folder) -> result (JSON; no absolute paths, no times)


def run_dataset(r: Runner, job: Job, folder: Path) -> dict:
    from bmocap_jax.data import humanml3d as layout
    from bmocap_jax.data import toy

    p = job.params
    if "path" in p:
        result = layout.load_split(p["path"], "all")
        return {"clips": len(result.clips), "problems": len(result.problems)}
    partial = folder / "data.partial"
    if partial.exists():
        shutil.rmtree(partial)
    if (folder / "data").exists():
        shutil.rmtree(folder / "data")
    summary = toy.write_toy_dataset(partial, clips=p["toy_clips"], seed=p["seed"],
                                    progress=r.progress)
    partial.rename(folder / "data")
    return {k: summary[k] for k in ("clips", "frames", "families", "splits")}


def run_trajectory(r: Runner, job: Job, folder: Path) -> dict:
    from bmocap_jax.configs.trajectory import TrajectoryConfig
    from bmocap_jax.stages import trajectory as driver

    cfg = config_base.from_dict(TrajectoryConfig, job.params["config"])
    data = r.data_root(job.input("data"))
    driver.train(cfg, folder, data, progress=r.progress)
    result = driver.evaluate(driver.load_trajectory_model(folder), data, "test")
    return {k: result[k] for k in ("clips", "model", "zero_velocity")}


def run_synthetic(r: Runner, job: Job, folder: Path) -> dict:
    from bmocap_jax.data import humanml3d as layout
    from bmocap_jax.stages import synth
    from bmocap_jax.synthesis.pipeline import SynthesisParams

    p = job.params
    if "path" in p:
        provenance = Path(p["path"]) / "provenance.json"
        out = fileio.read_json(provenance) if provenance.is_file() else {}
        return {"clips": len(layout.read_split(p["path"], "all")),
                **{k: out[k] for k in ("retention", "growth_per_generation") if k in out}}
    base = synth.SynthConfig()
    cfg = dataclasses.replace(
        base, seed=p["seed"], synthesis=SynthesisParams(multiplier=p["multiplier"]),
        evolution=dataclasses.replace(base.evolution, generations=p["generations"]),
    )
    prior = r.prior()  # the one prior_name() named in the job's params
    trajectory = job.input("trajectory")
    summary = synth.synthesize_dataset(
        r.data_root(job.input("data")), folder / "data", cfg, prior,
        None if trajectory is None else r.folder(trajectory), progress=r.progress,
    )
    keep = ("motions", "frames", "source_clips", "source_frames", "multiplier_achieved",
            "retention", "growth_per_generation")
    physics = summary.get("physics", {})
    return {**{k: summary[k] for k in keep}, "prior": prior.name,
            "physics": physics.get("table", physics)}


def run_coverage(r: Runner, job: Job, folder: Path) -> dict:
    from bmocap_jax.stages.coverage import load_joint_set
    from bmocap_jax.synthesis import coverage as cov

    real, _ = load_joint_set(r.data_root(job.input("data")))
    syn, _ = load_joint_set(r.data_root(job.input("synthetic")))
    spec = r.prior().frame_spec
    real_h, syn_h = cov.bone_histograms(real, spec), cov.bone_histograms(syn, spec)
    table = cov.coverage_table(real_h, syn_h)
    figures = []
    for bone in cov.DEFAULT_FIGURE_BONES:
        fig = cov.density_figure(real_h, syn_h, bone, labels=("Real", "Synthetic"))
        name = bone.replace("->", "_to_") + ".png"
        with fileio.atomic_path(folder / name) as tmp:
            fig.savefig(tmp, format="png", dpi=90)
        figures.append(name)
    bones = {b: {"js": float(table.js[i]), "tv": float(table.tv[i]),
                 "expansion": float(table.expansion[i])} for i, b in enumerate(table.bones)}
    return {"bones": bones, "mean": {k: float(v) for k, v in table.mean.items()},
            "figures": figures, "real_frames": int(len(real)), "synthetic_frames": int(len(syn))}


def run_evaluator(r: Runner, job: Job, folder: Path) -> dict:
    from bmocap_jax.configs.evaluator import EvaluatorTrainConfig
    from bmocap_jax.stages.evaluator import train_evaluator

    p = job.params
    if "path" in p:
        return {"pretrained": True}
    cfg = config_base.from_dict(EvaluatorTrainConfig, p["config"])
    train_evaluator(r.data_root(job.input("data")), folder, cfg, seed=p["seed"],
                    progress=r.progress)
    return {"pretrained": False}


def run_tokenizer(r: Runner, job: Job, folder: Path) -> dict:
    from bmocap_jax.configs.tokenizer import TokenizerConfig
    from bmocap_jax.stages import sweep
    from bmocap_jax.stages import tokenizer as driver

    p = job.params
    if "pretrained" in p:
        return {"pretrained": True, "num_codes": r.tokenizer(job).num_codes}
    cfg = config_base.from_dict(TokenizerConfig, p["config"])
    synthetic = job.input("synthetic")
    out = driver.train(cfg, folder, r.data_root(job.input("data")),
                       None if synthetic is None else r.data_root(synthetic),
                       progress=r.progress)
    last = {k: float(v) for k, v in out["last"].items() if isinstance(v, (int, float))}
    return {"pretrained": False, "num_codes": cfg.model.num_codes, "ratio": cfg.data.ratio,
            "steps": out["steps"], "last": last, **sweep.codebook_history(folder)}


def _pooled_groups(result: dict, group_of: Callable[[str], str | None]) -> dict[str, float]:
    """Per-frame MPJPE pooled over the subsets each paper group holds."""
    sums: dict[str, float] = {}
    frames: dict[str, int] = {}
    for subset, value in result["mpjpe_mm_by_group"].items():
        group = group_of(subset)
        if group is None:
            continue
        n = result["frames_by_group"][subset]
        sums[group] = sums.get(group, 0.0) + value * n
        frames[group] = frames.get(group, 0) + n
    return {g: sums[g] / frames[g] for g in sorted(sums)}


def _ood(r: Runner, tokenizer, job: Job) -> dict:
    from bmocap_jax.stages import tokenizer as driver

    spec = job.params["ood"]
    if "motionx" in spec:
        from bmocap_jax.data import motionx

        loaded = motionx.load_motionx(spec["motionx"], fps=spec["fps"],
                                      min_frames=tokenizer.downsampling)
        res = driver.evaluate(tokenizer, spec["motionx"], clips=loaded.clips,
                              groups={c.id: c.group for c in loaded.clips})
        groups = _pooled_groups(res, motionx.paper_group)
    else:
        res = driver.evaluate(tokenizer, r.data_root(job.input("data")), spec["split"])
        groups = {}
    return {"overall": res["mpjpe_mm"], "subsets": res["mpjpe_mm_by_group"],
            "subset_clips": res["frames_by_group"], "groups": groups,
            "clips": res["clips"], "utilization": res["utilization"]}


def run_tokenizer_eval(r: Runner, job: Job, folder: Path) -> dict:
    from bmocap_jax.evaluation.reconstruction import ERROR_NAMES
    from bmocap_jax.stages import tokenizer as driver

    p = job.params
    tokenizer = r.tokenizer(job.input("tokenizer"))
    data = r.data_root(job.input("data"))
    test = driver.evaluate(tokenizer, data, "test")
    out = {"test": {k: test[k] for k in (*ERROR_NAMES, "mpjpe_mm", "utilization", "perplexity",
                                         "clips")},
           "num_codes": tokenizer.num_codes}
    fid = driver.reconstruction_fid(tokenizer, r.evaluator_root(job.input("evaluator")), data,
                                    "test", seed=p["seed"], repeats=p["repeats"], crops="eval")
    out["fid"] = _metrics(fid["evaluation"]["pred"])
    out["real"] = _metrics(fid["evaluation"]["gt"])
    out["ood"] = _ood(r, tokenizer, job)
    return out


def run_text_features(r: Runner, job: Job, folder: Path) -> dict:
    from bmocap_jax.stages import text_features

    encoder = r.text_encoder(job)
    index = text_features.write_text_features(r.data_root(job.input("data")), folder / "cache",
                                              encoder, progress=r.progress)
    return {"encoder": encoder.kind, "texts": index.get("texts", index.get("count"))}


def run_generator(r: Runner, job: Job, folder: Path) -> dict:
    from bmocap_jax.configs.generator import GeneratorConfig
    from bmocap_jax.stages import generate
    from bmocap_jax.stages import generator as driver
    from bmocap_jax.stages import tokenizer as tokenizer_stage

    p = job.params
    if "pretrained" in p:
        return {"pretrained": True, "num_codes": r.generator(job).config.num_codes}
    cfg = config_base.from_dict(GeneratorConfig, p["config"])
    tokenizer = r.tokenizer(job.input("tokenizer"))
    data = r.data_root(job.input("data"))
    features = job.input("text_features")
    tokens = tokenizer_stage.tokenize_dataset(tokenizer, data, folder / "tokens",
                                              seed=cfg.run.seed, progress=False)
    init = job.input("init")
    init_from = None
    if init is not None:
        source = r.generator(init)
        init_from = source.meta["path"]
    validate = None
    evaluator_job = job.input("evaluator")
    if evaluator_job is not None:
        from bmocap_jax.interop.t2m_evaluator import load_evaluator

        validate = generate.fid_validation(tokenizer, r.text_encoder(features),
                                           load_evaluator(r.evaluator_root(evaluator_job)),
                                           data, "val", batch_size=8, seed=cfg.run.seed)
    run = driver.train(cfg, folder / "workdir", folder / "tokens",
                       r.folder(features) / "cache", init_from=init_from, validate=validate,
                       progress=r.progress)
    last = {k: float(v) for k, v in run["last"].items() if isinstance(v, (int, float))}
    return {"pretrained": False, "num_codes": cfg.model.num_codes, "steps": cfg.run.steps,
            "clips_tokenized": tokens.get("clips"), "last": last,
            "init": None if init is None else init.name}


def _generator_inputs(r: Runner, job: Job):
    from bmocap_jax.interop.t2m_evaluator import load_evaluator

    gen_job = job.input("generator")
    generator = r.generator(gen_job)
    tokenizer = r.tokenizer(gen_job.input("tokenizer"))
    encoder = r.text_encoder(gen_job.input("text_features"))
    evaluator = load_evaluator(r.evaluator_root(job.input("evaluator")))
    data = r.data_root(gen_job.input("data"))
    return generator, tokenizer, encoder, evaluator, data


def _metrics(entry: dict) -> dict:
    return {k: {"mean": float(v["mean"]), "ci95": float(v["ci95"])}
            for k, v in entry.items() if isinstance(v, dict) and "mean" in v}


def run_generator_eval(r: Runner, job: Job, folder: Path) -> dict:
    from bmocap_jax.stages import generate

    p = job.params
    generator, tokenizer, encoder, evaluator, data = _generator_inputs(r, job)
    res = generate.evaluate_generator(generator, tokenizer, encoder, evaluator, data, "test",
                                      repeats=p["repeats"], seed=p["seed"],
                                      mm_samples=p["mm_samples"], progress=r.progress)
    return {"pred": _metrics(res["pred"]), "gt": _metrics(res["gt"])}


def run_continuation(r: Runner, job: Job, folder: Path) -> dict:
    from bmocap_jax.stages import continuation

    p = job.params
    generator, tokenizer, encoder, evaluator, data = _generator_inputs(r, job)
    res = continuation.evaluate_continuation(
        generator, tokenizer, encoder, evaluator, data, p["prefix_frames"], "test",
        repeats=p["repeats"], seed=p["seed"], progress=r.progress,
    )
    seam = {k: res["seam"][k] for k in ("prefix_frames", "generated_jump_m_s", "real_jump_m_s",
                                        "no_continuation", "samples")}
    return {"pred": _metrics(res["pred"]), "gt": _metrics(res["gt"]), "seam": seam}


KINDS: dict[str, Callable[[Runner, Job, Path], dict]] = {
    "dataset": run_dataset,
    "trajectory": run_trajectory,
    "synthetic": run_synthetic,
    "coverage": run_coverage,
    "evaluator": run_evaluator,
    "tokenizer": run_tokenizer,
    "tokenizer_eval": run_tokenizer_eval,
    "text_features": run_text_features,
    "generator": run_generator,
    "generator_eval": run_generator_eval,
    "continuation": run_continuation,
}


# --------------------------------------------------------------------------------------------
# Experiments


def load_experiment(path: str | Path):
    return config_base.load_python_file(path, "experiment", REQUIRED)


def scale_config(name: str, seed: int | None = None) -> ScaleConfig:
    if name not in SCALES:
        raise ConfigError(f"--scale must be one of {', '.join(SCALES)}, got {name!r}")
    scale = SCALES[name]
    return scale if seed is None else dataclasses.replace(scale, seed=seed)


def run_experiment(path: str | Path, workdir: str | Path, scale: ScaleConfig,
                   inputs: Inputs = Inputs(), progress: bool = True) -> dict:
    """Run (or resume) every member of one experiment; returns {member: result}, and writes
    WORKDIR/NAME/experiment.json (the file, scale and member jobs) for `report`."""
    module = load_experiment(path)
    plan = Plan(scale, inputs)
    members = module.members(plan)
    runner = Runner(workdir, inputs, progress)
    results = {}
    for i, (name, job) in enumerate(members.items()):
        state = "done" if runner.done(job) else "to run"
        runner.say(f"[{module.NAME} {i + 1}/{len(members)}] {name}: {job.name} ({state})")
        results[name] = runner.result(job)
    record = {"name": module.NAME, "file": Path(path).name, "path": str(Path(path).resolve()),
              "scale": dataclasses.asdict(scale),
              "order": getattr(module, "ORDER", 99),
              "members": [[n, j.name] for n, j in members.items()]}
    fileio.write_json(Path(workdir) / module.NAME / EXPERIMENT_FILE, record)
    times = Path(workdir) / module.NAME / "seconds.json"
    previous = fileio.read_json(times) if times.is_file() else {}
    fileio.write_json(times, {**previous, **{k: round(v, 1) for k, v in runner.seconds.items()}})
    return results


def member_results(workdir: str | Path, name: str) -> tuple[dict, dict[str, dict]]:
    """(the experiment record, {member: result}) of a finished experiment in WORKDIR."""
    workdir = Path(workdir)
    record = fileio.read_json(workdir / name / EXPERIMENT_FILE)
    results = {}
    for member, job in record["members"]:
        path = workdir / JOBS_DIR / job / RESULT
        if not path.is_file():
            raise DataError(f"{workdir}: member {member} of {name} ({job}) has not finished; "
                            "run the experiment again to finish it")
        results[member] = fileio.read_json(path)
    return record, results
