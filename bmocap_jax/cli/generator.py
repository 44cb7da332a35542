"""`bmocap generator train`: train or fine-tune the text-to-motion transformer on tokens."""

from __future__ import annotations

import argparse
from pathlib import Path

from bmocap_jax.cli.arguments import (
    add_distributed_arguments,
    add_generation_arguments,
    check_resume,
    generation_models,
    start_distributed,
)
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
    add_distributed_arguments(train)
    val = train.add_argument_group(
        "validation (T2M-GPT's: greedy generations of the val split every run.eval_every steps; "
        "the lowest FID is kept in WORKDIR/best_fid)"
    )
    val.add_argument("--val-data", type=Path, default=None, help="a HumanML3D-layout folder")
    val.add_argument("--val-split", default="val")
    val.add_argument("--evaluator", type=Path, default=None, help="a text-motion evaluator")
    val.add_argument(
        "--tokenizer", type=Path, default=None, help="the tokenizer that made --tokens"
    )
    val.add_argument(
        "--clip", type=Path, default=None, help="CLIP weights, when the text features are CLIP's"
    )
    val.add_argument(
        "--val-batch-size", type=int, default=32, help="R-precision batch (the protocol's 32)"
    )
    train.set_defaults(func=run_train)
    ev = cmds.add_parser("eval", help="T2M-GPT's generation benchmark with 95%% intervals")
    add_generation_arguments(ev, samples=False)
    ev.add_argument(
        "--data", type=Path, required=True, help="a captioned dataset (HumanML3D layout)"
    )
    ev.add_argument("--evaluator", type=Path, required=True, help="a text-motion evaluator folder")
    ev.add_argument("--split", default="test")
    ev.add_argument("--repeats", type=int, default=20)
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument(
        "--mm-samples",
        type=int,
        default=0,
        help="generations per text for MultiModality (T2M-GPT: 30)",
    )
    ev.add_argument("--batch-size", type=int, default=32)
    ev.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    ev.set_defaults(func=run_eval)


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
    check_resume(args.workdir, args.resume, driver.CHECKPOINTS)
    start_distributed(args)
    validate = validation_from_args(args, cfg)
    out = driver.train(
        cfg, args.workdir, args.tokens, args.text_features, init_from=args.init, validate=validate
    )
    last = out["last"]
    print(
        f"trained to step {out['steps']} in {args.workdir}"
        + (f" ({out['resumed_from']})" if out["resumed_from"] else "")
    )
    if last:
        print(f"loss {last['loss']:.4f}  accuracy {last['accuracy']:.3f}")
    if out["best_fid"] is not None:
        best = out["best_fid"]
        print(f"best validation FID {best['fid']:.4f} at step {best['step']} "
              f"({args.workdir / driver.BEST_FID})")
    else:
        print("no validation (give --val-data, --evaluator and --tokenizer to keep a best-FID "
              "checkpoint)")
    return 0


def validation_from_args(args: argparse.Namespace, cfg):
    """The validation the --val-data flags ask for (all three or none), its text encoder
    rebuilt from the text-feature cache and checked against it."""
    from bmocap_jax.interop.t2m_evaluator import load_evaluator
    from bmocap_jax.stages import generate, text_features
    from bmocap_jax.stages.tokenizer import tokenizer_hash

    given = {"--val-data": args.val_data, "--evaluator": args.evaluator,
             "--tokenizer": args.tokenizer}
    if all(v is None for v in given.values()):
        return None
    missing = [k for k, v in given.items() if v is None]
    if missing:
        raise ConfigError(f"validation needs --val-data, --evaluator and --tokenizer; "
                          f"missing {', '.join(missing)}")
    _, meta = text_features.load_text_features(args.text_features)
    kind = meta.get("encoder", {}).get("kind")
    encoder = text_features.build_encoder(kind, args.clip)
    text_features.load_text_features(args.text_features, fingerprint=encoder.fingerprint)
    tokenizer = generate.load_tokenizer_source(args.tokenizer)
    want = text_tokens.read_token_index(args.tokens)["tokenizer_hash"]
    if tokenizer_hash(tokenizer) != want:
        raise ConfigError(f"--tokenizer {args.tokenizer} is not the tokenizer that made "
                          f"{args.tokens} ({want})")
    return generate.fid_validation(
        tokenizer, encoder, load_evaluator(args.evaluator), args.val_data, args.val_split,
        batch_size=args.val_batch_size, seed=cfg.run.seed,
    )


def run_eval(args: argparse.Namespace) -> int:
    from bmocap_jax import fileio
    from bmocap_jax.evaluation import protocol
    from bmocap_jax.interop.t2m_evaluator import load_evaluator
    from bmocap_jax.stages import generate

    if args.repeats < 1:
        raise ConfigError(f"--repeats must be at least 1, got {args.repeats}")
    generator, tokenizer, encoder, _ = generation_models(args)
    results = generate.evaluate_generator(
        generator,
        tokenizer,
        encoder,
        load_evaluator(args.evaluator),
        args.data,
        args.split,
        repeats=args.repeats,
        seed=args.seed,
        mm_samples=args.mm_samples,
        batch_size=args.batch_size,
        progress=True,
    )
    print(protocol.markdown_table(results, pred_name="Generated"))
    if args.out is not None:
        fileio.write_json(args.out, results)
        print(f"wrote {args.out}")
    return 0
