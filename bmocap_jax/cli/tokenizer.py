"""`bmocap tokenizer train|eval|encode|decode` and `bmocap tokenize` (re-tokenise a dataset)."""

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
from bmocap_jax.configs import tokenizer as tokenizer_config
from bmocap_jax.stages import tokenizer as driver


def register(sub: argparse._SubParsersAction) -> None:
    group = sub.add_parser("tokenizer", help="train, evaluate and use the VQ-VAE motion tokenizer")
    cmds = group.add_subparsers(dest="tokenizer_command", metavar="ACTION")
    cmds.required = True

    train = cmds.add_parser(
        "train", help="train a tokenizer (real data, optionally mixed with synthetic)"
    )
    train.add_argument("--data", type=Path, required=True, help="real dataset (HumanML3D layout)")
    train.add_argument(
        "--synthetic", type=Path, default=None, help="synthetic dataset (HumanML3D layout)"
    )
    train.add_argument(
        "--ratio", default=None, help="real:synthetic windows, e.g. 1:2 (1:0 = real only)"
    )
    train.add_argument(
        "--config", default="cpu_small", help="cpu_small | paper | experiments/FILE.py"
    )
    train.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                       help="override a config field, e.g. --set model.num_codes=4096 (repeatable)")
    train.add_argument("--workdir", type=Path, required=True)
    train.add_argument("--resume", action="store_true", help="continue the run in WORKDIR")
    train.add_argument("--init-from", type=Path, default=None,
                       help="start from another tokenizer workdir or a converted T2M-GPT folder")
    train.add_argument(
        "--steps", type=positive_int, default=None, help="shorthand for --set run.steps=N (N >= 1)"
    )
    train.add_argument("--seed", type=int, default=None, help="shorthand for --set run.seed=S")
    train.add_argument(
        "--meta", type=Path, default=None,
        help="T2M-GPT's meta folder (mean.npy, std.npy) to normalise with; shorthand for "
        "--set data.meta=DIR (without it the evaluator-style statistics are derived from "
        "DATA's Mean/Std; which was used is recorded in WORKDIR/run.json)",
    )
    add_strict_argument(train)
    add_distributed_arguments(train)
    train.set_defaults(func=run_train)

    ev = cmds.add_parser(
        "eval", help="reconstruct whole clips: MPJPE (mm), code utilisation, perplexity"
    )
    ev.add_argument("--workdir", type=Path, required=True)
    ev.add_argument("--data", type=Path, required=True)
    ev.add_argument("--split", default="test")
    ev.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    ev.add_argument(
        "--evaluator", type=Path, default=None, help="an evaluator (adds reconstruction FID)"
    )
    ev.add_argument("--seed", type=int, default=0,
                    help="seed of the evaluation crops and the evaluator's batch shuffles")
    ev.add_argument(
        "--crops", choices=driver.CROP_MODES, default="whole",
        help="whole: every clip whole (the paper's MPJPE); eval: T2M-GPT's evaluation crops of "
        "the captioned clips, each reconstructed on its own (MPJPE and FID on the same crops)",
    )
    ev.set_defaults(func=run_eval)

    enc = cmds.add_parser(
        "encode", help="FEATS.npy (T,263) or (N,T,263) -> codes (T/4,) or (N,T/4)"
    )
    enc.add_argument("--workdir", type=Path, required=True)
    enc.add_argument("features", type=Path)
    enc.add_argument("out", type=Path)
    enc.set_defaults(func=run_encode)

    dec = cmds.add_parser(
        "decode", help="CODES.npy (L,) or (N,L) -> features (4L,263) or (N,4L,263)"
    )
    dec.add_argument("--workdir", type=Path, required=True)
    dec.add_argument("codes", type=Path)
    dec.add_argument("out", type=Path)
    dec.set_defaults(func=run_decode)

    tok = sub.add_parser(
        "tokenize",
        help="tokenise a dataset split into a text-token folder (the generator's training data)",
        description="T2M-GPT's dataset_tokenize: the clips of --split (train) with "
        "40 <= frames < 200, each cropped once to a multiple of the tokenizer's downsampling at "
        "a seeded random offset -> OUT/ID.npy and OUT/tokens.json (docs/generator.md).",
    )
    tok.add_argument("--workdir", type=Path, required=True, help="the tokenizer's workdir")
    tok.add_argument("--data", type=Path, required=True, help="dataset (HumanML3D layout)")
    tok.add_argument("--out", type=Path, required=True, help="the token folder to write")
    tok.add_argument("--split", default="train", help="split to tokenise (default: train)")
    tok.add_argument("--seed", type=int, default=0, help="seed of the crop offsets (default 0)")
    tok.add_argument(
        "--batch-size", type=positive_int, default=16, help="clips per encoder batch"
    )
    tok.add_argument("--no-progress", action="store_true", help="no progress bar")
    tok.set_defaults(func=run_tokenize)


def resolve_config(args: argparse.Namespace) -> tokenizer_config.TokenizerConfig:
    overrides = list(args.overrides)
    if args.ratio is not None:
        overrides.append(f"data.ratio={args.ratio}")
    if args.steps is not None:
        overrides.append(f"run.steps={args.steps}")
    if args.seed is not None:
        overrides.append(f"run.seed={args.seed}")
    if getattr(args, "meta", None) is not None:
        overrides.append(f"data.meta={args.meta}")
    return tokenizer_config.get_config(args.config, overrides)


def run_train(args: argparse.Namespace) -> int:
    cfg = resolve_config(args)
    if args.synthetic is None and cfg.data.ratio.split(":")[-1].strip() not in ("0",):
        if args.ratio is None:  # the preset asks for synthetic data but none was given: real only
            cfg = tokenizer_config.apply_overrides(cfg, ["data.ratio=1:0"])
            print("no --synthetic data given: training on real data only (ratio 1:0)")
    check_resume(args.workdir, args.resume, driver.CHECKPOINTS)
    start_distributed(args)
    out = driver.train(
        cfg, args.workdir, args.data, args.synthetic, init_from=args.init_from, strict=args.strict
    )
    last = out["last"]
    print(
        f"trained to step {out['steps']} in {args.workdir}"
        + (f" ({out['resumed_from']})" if out["resumed_from"] else "")
    )
    if out["skipped"]:
        print(
            f"skipped {out['skipped']} listed clips (missing, broken or shorter than the "
            f"{cfg.data.window}-frame window; listed under 'clips' in {args.workdir / 'run.json'})"
        )
    if last:
        print(
            f"loss {last['loss']:.4f}  recon {last['recon_loss']:.4f}  "
            f"perplexity {last['perplexity']:.1f}  "
            f"active codes {int(last['active_codes'])}/{cfg.model.num_codes}"
        )
    return 0


def _markdown(result: dict) -> str:
    lines = ["| metric | value |", "|---|---:|"]
    for key in (
        "clips",
        "frames",
        "crops",
        "mpjpe_mm",
        "mpjpe_global_mm",
        "mpjpe_root_aligned_mm",
        "mpjpe_true_root_mm",
        "root_fde_mm",
        "utilization",
        "perplexity",
        "fid",
        "r_precision_top1",
        "r_precision_top1_real",
    ):
        if key in result:
            value = result[key]
            lines.append(
                f"| {key} | {value:.4g} |" if isinstance(value, float) else f"| {key} | {value} |"
            )
    for group, value in result.get("mpjpe_mm_by_group", {}).items():
        lines.append(f"| mpjpe_mm [{group}] | {value:.1f} |")
    return "\n".join(lines)


def run_eval(args: argparse.Namespace) -> int:
    tokenizer = driver.load_tokenizer(args.workdir)
    result = driver.evaluate(tokenizer, args.data, args.split, crops=args.crops, seed=args.seed)
    if args.evaluator is not None:
        fid = driver.reconstruction_fid(
            tokenizer, args.evaluator, args.data, args.split, seed=args.seed, crops=args.crops
        )
        result.update({k: v for k, v in fid.items() if k != "evaluation"})
        result["fid_evaluation"] = fid["evaluation"]
    print(_markdown(result))
    if args.out is not None:
        fileio.write_json(args.out, result)
        print(f"wrote {args.out}")
    return 0


def run_encode(args: argparse.Namespace) -> int:
    out = driver.encode_file(driver.load_tokenizer(args.workdir), args.features, args.out)
    if out["cropped_from"]:
        print(
            f"cropped {out['cropped_from']} frames to {out['frames']} "
            "(a multiple of the downsampling)"
        )
    print(f"wrote {args.out}: codes {out['shape']}")
    return 0


def run_decode(args: argparse.Namespace) -> int:
    out = driver.decode_file(driver.load_tokenizer(args.workdir), args.codes, args.out)
    print(f"wrote {args.out}: features {out['shape']}")
    return 0


def run_tokenize(args: argparse.Namespace) -> int:
    tokenizer = driver.load_tokenizer(args.workdir)
    out = driver.tokenize_dataset(
        tokenizer,
        args.data,
        args.out,
        args.split,
        seed=args.seed,
        batch_size=args.batch_size,
        progress=not args.no_progress,
    )
    print(
        f"wrote {out['clips']} token files and tokens.json to {args.out} "
        f"(split {out['split']}, seed {out['seed']}, tokenizer {out['tokenizer_hash'][:12]})"
    )
    print(
        f"skipped {out['skipped']} clips: {out['too_short']} too short "
        f"(< {out['min_frames']} frames), {out['too_long']} too long "
        f"(>= {out['max_frames']} frames), {out['problems']} missing or broken "
        "(listed under 'skipped' in tokens.json)"
    )
    return 0
