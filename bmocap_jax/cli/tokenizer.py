"""`bmocap tokenizer train|eval|encode|decode` and `bmocap tokenize` (re-tokenise a dataset)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from bmocap_jax.configs import tokenizer as tokenizer_config
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import io
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.training import tokenizer as driver


def register(sub: argparse._SubParsersAction) -> None:
    group = sub.add_parser("tokenizer", help="train, evaluate and use the VQ-VAE motion tokenizer")
    cmds = group.add_subparsers(dest="tokenizer_command", metavar="ACTION")
    cmds.required = True

    train = cmds.add_parser("train", help="train a tokenizer (real data, optionally mixed with synthetic)")
    train.add_argument("--data", type=Path, required=True, help="real dataset (HumanML3D layout)")
    train.add_argument("--synthetic", type=Path, default=None, help="synthetic dataset (HumanML3D layout)")
    train.add_argument("--ratio", default=None, help="real:synthetic windows, e.g. 1:2 (1:0 = real only)")
    train.add_argument("--config", default="cpu_small", help="cpu_small | paper | experiments/FILE.py")
    train.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                       help="override a config field, e.g. --set model.num_codes=4096 (repeatable)")
    train.add_argument("--workdir", type=Path, required=True)
    train.add_argument("--resume", action="store_true", help="continue the run in WORKDIR")
    train.add_argument("--init-from", type=Path, default=None,
                       help="start from another tokenizer workdir or a converted T2M-GPT folder")
    train.add_argument("--steps", type=int, default=None, help="shorthand for --set run.steps=N")
    train.add_argument("--seed", type=int, default=None, help="shorthand for --set run.seed=S")
    train.set_defaults(func=run_train)

    ev = cmds.add_parser("eval", help="reconstruct whole clips: MPJPE (mm), code utilisation, perplexity")
    ev.add_argument("--workdir", type=Path, required=True)
    ev.add_argument("--data", type=Path, required=True)
    ev.add_argument("--split", default="test")
    ev.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    ev.add_argument("--evaluator", type=Path, default=None, help="an evaluator (adds reconstruction FID)")
    ev.add_argument("--seed", type=int, default=0, help="seed of the evaluator's batch shuffles")
    ev.set_defaults(func=run_eval)

    enc = cmds.add_parser("encode", help="FEATS.npy (T,263) or (N,T,263) -> codes (T/4,) or (N,T/4)")
    enc.add_argument("--workdir", type=Path, required=True)
    enc.add_argument("features", type=Path)
    enc.add_argument("out", type=Path)
    enc.set_defaults(func=run_encode)

    dec = cmds.add_parser("decode", help="CODES.npy (L,) or (N,L) -> features (4L,263) or (N,4L,263)")
    dec.add_argument("--workdir", type=Path, required=True)
    dec.add_argument("codes", type=Path)
    dec.add_argument("out", type=Path)
    dec.set_defaults(func=run_decode)

    tok = sub.add_parser("tokenize", help="re-tokenise a whole dataset (the generator's training targets)")
    tok.add_argument("--workdir", type=Path, required=True)
    tok.add_argument("--data", type=Path, required=True)
    tok.add_argument("--out", type=Path, required=True)
    tok.add_argument("--split", default="all")
    tok.set_defaults(func=run_tokenize)


def resolve_config(args: argparse.Namespace) -> tokenizer_config.TokenizerConfig:
    overrides = list(args.overrides)
    if args.ratio is not None:
        overrides.append(f"data.ratio={args.ratio}")
    if args.steps is not None:
        overrides.append(f"run.steps={args.steps}")
    if args.seed is not None:
        overrides.append(f"run.seed={args.seed}")
    return tokenizer_config.get_config(args.config, overrides)


def run_train(args: argparse.Namespace) -> int:
    cfg = resolve_config(args)
    if args.synthetic is None and cfg.data.ratio.split(":")[-1].strip() not in ("0",):
        if args.ratio is None:  # the preset asks for synthetic data but none was given: real only
            cfg = tokenizer_config.apply_overrides(cfg, ["data.ratio=1:0"])
            print("no --synthetic data given: training on real data only (ratio 1:0)")
    has_run = (args.workdir / driver.CHECKPOINTS).is_dir() and any((args.workdir / driver.CHECKPOINTS).iterdir())
    if has_run and not args.resume:
        raise ConfigError(f"{args.workdir} already holds a run; pass --resume to continue it or choose another --workdir")
    if args.resume and not has_run:
        raise ConfigError(f"--resume: {args.workdir} holds no checkpoint to continue")
    out = driver.train(cfg, args.workdir, args.data, args.synthetic, init_from=args.init_from)
    last = out["last"]
    print(f"trained to step {out['steps']} in {args.workdir}" + (f" ({out['resumed_from']})" if out["resumed_from"] else ""))
    if last:
        print(f"loss {last['loss']:.4f}  recon {last['recon_loss']:.4f}  perplexity {last['perplexity']:.1f}  "
              f"active codes {int(last['active_codes'])}/{cfg.model.num_codes}")
    return 0


def _markdown(result: dict) -> str:
    lines = ["| metric | value |", "|---|---:|"]
    for key in ("clips", "frames", "mpjpe_mm", "mpjpe_root_aligned_mm", "utilization", "perplexity", "fid",
                "r_precision_top1", "r_precision_top1_real"):
        if key in result:
            value = result[key]
            lines.append(f"| {key} | {value:.4g} |" if isinstance(value, float) else f"| {key} | {value} |")
    for group, value in result.get("mpjpe_mm_by_group", {}).items():
        lines.append(f"| mpjpe_mm [{group}] | {value:.1f} |")
    return "\n".join(lines)


def run_eval(args: argparse.Namespace) -> int:
    tokenizer = driver.load_tokenizer(args.workdir)
    result = driver.evaluate(tokenizer, args.data, args.split)
    if args.evaluator is not None:
        fid = driver.reconstruction_fid(tokenizer, args.evaluator, args.data, args.split, seed=args.seed)
        result.update({k: v for k, v in fid.items() if k != "evaluation"})
        result["fid_evaluation"] = fid["evaluation"]
    print(_markdown(result))
    if args.out is not None:
        io.write_json(args.out, result)
        print(f"wrote {args.out}")
    return 0


def run_encode(args: argparse.Namespace) -> int:
    tokenizer = driver.load_tokenizer(args.workdir)
    feats = layout.validate_features(layout.load_npy(args.features), str(args.features), min_frames=tokenizer.downsampling)
    single = feats.ndim == 2
    batch = feats[None] if single else feats
    n = (batch.shape[1] // tokenizer.downsampling) * tokenizer.downsampling
    if n != batch.shape[1]:
        print(f"cropping {batch.shape[1]} frames to {n} (a multiple of {tokenizer.downsampling})")
    codes = tokenizer.encode(batch[:, :n])
    io.save_npy(args.out, codes[0] if single else codes)
    print(f"wrote {args.out}: codes {(codes[0] if single else codes).shape}")
    return 0


def run_decode(args: argparse.Namespace) -> int:
    tokenizer = driver.load_tokenizer(args.workdir)
    codes = layout.load_npy(args.codes)
    if codes.ndim not in (1, 2) or not np.issubdtype(codes.dtype, np.integer):
        raise DataError(f"{args.codes}: expected integer codes of shape (L,) or (N, L), got {codes.dtype} {codes.shape}")
    if codes.size and (codes.min() < 0 or codes.max() >= tokenizer.num_codes):
        raise DataError(f"{args.codes}: codes must lie in [0, {tokenizer.num_codes}), got [{codes.min()}, {codes.max()}]")
    single = codes.ndim == 1
    feats = tokenizer.decode(codes[None] if single else codes)
    io.save_npy(args.out, feats[0] if single else feats)
    print(f"wrote {args.out}: features {(feats[0] if single else feats).shape}")
    return 0


def run_tokenize(args: argparse.Namespace) -> int:
    tokenizer = driver.load_tokenizer(args.workdir)
    out = driver.tokenize_dataset(tokenizer, args.data, args.out, args.split)
    print(f"wrote {out['clips']} token files to {args.out} ({out['problems']} clips skipped)")
    return 0
