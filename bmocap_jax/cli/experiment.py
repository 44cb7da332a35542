"""`bmocap experiment run FILE... --scale cpu|paper --workdir W` and `bmocap experiment report W`:
the paper's tables as cached, seeded jobs (stages.experiment)."""

from __future__ import annotations

import argparse
from pathlib import Path

from bmocap_jax.configs.experiment import SCALES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("experiment", help="run the paper's experiments and report their tables")
    actions = p.add_subparsers(dest="action", required=True)

    r = actions.add_parser("run", help="run (or resume) experiments; finished jobs are reused")
    r.add_argument("experiments", type=Path, nargs="+", help="experiments/FILE.py ...")
    r.add_argument("--scale", choices=list(SCALES), default="cpu",
                   help="tiny (seconds, the tests), cpu (the embedded data, minutes per job) "
                   "or paper (HumanML3D, one GPU)")
    r.add_argument("--workdir", type=Path, required=True)
    r.add_argument("--seed", type=int, default=None, help="the scale's seed (default 0)")
    r.add_argument("--data", type=Path, default=None,
                   help="a HumanML3D folder (default: the embedded dataset, generated)")
    r.add_argument("--synthetic", type=Path, default=None,
                   help="a finished synthetic set (default: synthesised from --data)")
    r.add_argument("--evaluator", type=Path, default=None,
                   help="a text-motion evaluator (needed at paper scale: T2M's, converted)")
    r.add_argument("--motionx", type=Path, default=None,
                   help="Motion-X++ in HumanML3D format for the out-of-distribution tables")
    r.add_argument("--t2mgpt-vq", type=Path, default=None,
                   help="T2M-GPT's VQ-VAE (.pth or converted folder), paper scale")
    r.add_argument("--t2mgpt-transformer", type=Path, default=None,
                   help="T2M-GPT's transformer (.pth or converted folder), paper scale")
    r.add_argument("--clip", type=Path, default=None, help="CLIP ViT-B/32 weights (paper scale)")
    r.add_argument("--prior-dir", type=Path, default=None, help="the Akhter & Black prior files")
    r.add_argument("--no-report", action="store_true", help="skip the report at the end")
    r.set_defaults(func=run)

    rep = actions.add_parser("report", help="tables (Markdown, JSON) and figures of a workdir")
    rep.add_argument("workdir", type=Path)
    rep.add_argument("--experiments", type=Path, default=None,
                     help="the folder of the experiment files (default: where they ran from)")
    rep.set_defaults(func=report)


def _inputs(args: argparse.Namespace):
    from bmocap_jax.stages.experiment import Inputs

    return Inputs(data=args.data, synthetic=args.synthetic, evaluator=args.evaluator,
                  motionx=args.motionx, t2mgpt_vq=args.t2mgpt_vq,
                  t2mgpt_transformer=args.t2mgpt_transformer, clip=args.clip,
                  prior_dir=args.prior_dir)


def run(args: argparse.Namespace) -> int:
    from bmocap_jax.stages import experiment as ex
    from bmocap_jax.stages import experiment_report

    scale = ex.scale_config(args.scale, args.seed)
    inputs = _inputs(args)
    modules = [ex.load_experiment(path) for path in args.experiments]  # all checked first
    ex.check_inputs(modules, scale, inputs)
    plan = ex.Plan(scale, inputs)
    for module in modules:  # every job of every file planned before any runs
        module.members(plan)
    for path in args.experiments:
        ex.run_experiment(path, args.workdir, scale, inputs)
    if not args.no_report:
        path = experiment_report.write_report(args.workdir)
        print(path.read_text())
        print(f"report: {path}")
    return 0


def report(args: argparse.Namespace) -> int:
    from bmocap_jax.stages import experiment_report

    path = experiment_report.write_report(args.workdir, args.experiments)
    print(path.read_text())
    print(f"report: {path}")
    return 0
