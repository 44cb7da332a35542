"""`bmocap trajectory train|eval|recover`: the root-trajectory recovery model."""

from __future__ import annotations

import argparse
from pathlib import Path

from bmocap_jax import fileio
from bmocap_jax.cli.arguments import (
    add_distributed_arguments,
    add_strict_argument,
    check_resume,
    positive_int,
    start_distributed,
)
from bmocap_jax.configs import trajectory as trajectory_config
from bmocap_jax.errors import ConfigError
from bmocap_jax.stages import trajectory as driver
from bmocap_jax.synthesis import trajectory as traj


def register(sub: argparse._SubParsersAction) -> None:
    group = sub.add_parser(
        "trajectory", help="train, evaluate and use the root-trajectory recovery model"
    )
    cmds = group.add_subparsers(dest="trajectory_command", metavar="ACTION")
    cmds.required = True

    train = cmds.add_parser(
        "train", help="train body features -> root features on a HumanML3D-layout folder"
    )
    train.add_argument(
        "--data",
        type=Path,
        default=None,
        help="dataset (HumanML3D layout); default: the embedded dataset "
        f"({driver.EMBEDDED_CLIPS} clips, "
        f"seed 0), written to WORKDIR/{driver.EMBEDDED_DIR}",
    )
    train.add_argument("--workdir", type=Path, required=True)
    train.add_argument(
        "--config", default="cpu_small", help="cpu_small | paper | experiments/FILE.py"
    )
    train.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                       help="override a config field, e.g. --set model.depth=6 (repeatable)")
    train.add_argument(
        "--steps", type=positive_int, default=None, help="shorthand for --set run.steps=N (N >= 1)"
    )
    train.add_argument("--seed", type=int, default=None, help="shorthand for --set run.seed=S")
    train.add_argument("--resume", action="store_true", help="continue the run in WORKDIR")
    add_strict_argument(train)
    add_distributed_arguments(train)
    train.set_defaults(func=run_train)

    ev = cmds.add_parser(
        "eval", help="whole-clip root trajectory errors: model vs zero-velocity baseline"
    )
    ev.add_argument("--workdir", type=Path, required=True)
    ev.add_argument(
        "--data",
        type=Path,
        default=None,
        help="dataset to evaluate on (default: the training data)",
    )
    ev.add_argument("--split", default="test")
    ev.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    ev.add_argument(
        "--pin-root",
        choices=driver.PIN_MODES,
        default=None,
        help="feed the model each clip re-encoded with its pelvis held still (xz: ground plane, "
        "xyz: also height), as synthetic pelvis-centred motions are; "
        "score against the real trajectory",
    )
    ev.add_argument(
        "--replace",
        default=",".join(traj.ROOT_GROUPS),
        help="comma-separated root groups the model predicts; the others come from the input "
        "features (e.g. root_linear_velocity,root_height keeps the encoded yaw rate)",
    )
    ev.set_defaults(func=run_eval)

    rec = cmds.add_parser(
        "recover", help="FEATS.npy (T,259|263) or (N,T,259|263) -> features with predicted root"
    )
    rec.add_argument("--workdir", type=Path, required=True)
    rec.add_argument("features", type=Path)
    rec.add_argument("out", type=Path)
    rec.set_defaults(func=run_recover)


def resolve_config(args: argparse.Namespace) -> trajectory_config.TrajectoryConfig:
    overrides = list(args.overrides)
    if args.steps is not None:
        overrides.append(f"run.steps={args.steps}")
    if args.seed is not None:
        overrides.append(f"run.seed={args.seed}")
    return trajectory_config.get_config(args.config, overrides)


def run_train(args: argparse.Namespace) -> int:
    cfg = resolve_config(args)
    check_resume(args.workdir, args.resume, driver.CHECKPOINTS)
    start_distributed(args)
    data = args.data if args.data is not None else driver.embedded_data(args.workdir)
    out = driver.train(cfg, args.workdir, data, strict=args.strict)
    last = out["last"]
    print(
        f"trained to step {out['steps']} in {args.workdir}"
        + (f" ({out['resumed_from']})" if out["resumed_from"] else "")
    )
    if out["skipped"]:
        print(
            f"skipped {out['skipped']} listed clips (missing, broken or shorter than "
            f"data.min_clip = {max(cfg.data.min_clip, 2)} rows; listed under 'clips' in "
            f"{args.workdir / 'run.json'})"
        )
    if last:
        print(
            f"loss {last['loss']:.4f}  feature {last['feature_loss']:.4f}  "
            f"window trajectory {last['trajectory_loss_m']:.3f} m"
        )
    return 0


def run_eval(args: argparse.Namespace) -> int:
    tm = driver.load_trajectory_model(args.workdir)
    data = args.data if args.data is not None else driver.training_data_of(args.workdir)
    replace = tuple(g.strip() for g in args.replace.split(",") if g.strip())
    try:
        traj.root_dims(replace)
    except ValueError as exc:
        raise ConfigError(f"--replace: {exc}") from exc
    result = driver.evaluate(tm, data, args.split, pin_root=args.pin_root, replace=replace)
    result["data"] = str(data)
    print(driver.markdown_table(result))
    if args.out is not None:
        fileio.write_json(args.out, result)
        print(f"wrote {args.out}")
    return 0


def run_recover(args: argparse.Namespace) -> int:
    out = driver.recover_file(driver.load_trajectory_model(args.workdir), args.features, args.out)
    print(f"wrote {args.out}: features {out['shape']}")
    return 0
