"""`bmocap generator train`: train or fine-tune the text-to-motion transformer on tokens."""

from __future__ import annotations

import argparse
from pathlib import Path

from bmocap_jax.configs import generator as generator_config
from bmocap_jax.data import text_tokens
from bmocap_jax.errors import ConfigError
from bmocap_jax.stages import generator as driver


def register(sub: argparse._SubParsersAction) -> None:
    group = sub.add_parser("generator", help="the text-to-motion transformer (T2M-GPT)")
    cmds = group.add_subparsers(dest="generator_command", metavar="ACTION")
    cmds.required = True
    train = cmds.add_parser(
        "train", help="train, resume or fine-tune a generator on a token folder"
    )
    train.add_argument(
        "--tokens", type=Path, required=True, help="a token folder (bmocap tokenize)"
    )
    train.add_argument(
        "--text-features",
        type=Path,
        required=True,
        help="a text-feature cache (bmocap text-features)",
    )
    train.add_argument("--workdir", type=Path, required=True)
    train.add_argument(
        "--config", default="cpu_small", help="cpu_small, paper, or an experiment file"
    )
    train.add_argument(
        "--init",
        type=Path,
        default=None,
        help="fine-tune from a generator workdir, T2M-GPT's net_best_fid.pth or a converted folder",
    )
    train.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="e.g. --set run.steps=500 --set init.token_rows=keep",
    )
    train.add_argument("--resume", action="store_true", help="continue the run in --workdir")
    train.set_defaults(func=run_train)


def resolve_config(args: argparse.Namespace) -> generator_config.GeneratorConfig:
    overrides = list(args.overrides)
    if not any(o.startswith("model.num_codes=") for o in overrides):
        # K comes from the tokens unless given
        overrides.append(
            f"model.num_codes={text_tokens.read_token_index(args.tokens)['num_codes']}"
        )
    return generator_config.get_config(args.config, overrides)


def run_train(args: argparse.Namespace) -> int:
    cfg = resolve_config(args)
    ckpts = args.workdir / driver.CHECKPOINTS
    has_run = ckpts.is_dir() and any(ckpts.iterdir())
    if has_run and not args.resume:
        raise ConfigError(
            f"{args.workdir} already holds a run; pass --resume to continue it "
            "or choose another --workdir"
        )
    if args.resume and not has_run:
        raise ConfigError(f"--resume: {args.workdir} holds no checkpoint to continue")
    out = driver.train(cfg, args.workdir, args.tokens, args.text_features, init_from=args.init)
    last = out["last"]
    print(
        f"trained to step {out['steps']} in {args.workdir}"
        + (f" ({out['resumed_from']})" if out["resumed_from"] else "")
    )
    if last:
        print(f"loss {last['loss']:.4f}  accuracy {last['accuracy']:.3f}")
    return 0
