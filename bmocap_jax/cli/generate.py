"""`bmocap generate`: prompts -> motions (features, joints, BVH, GIF) with a trained generator."""

from __future__ import annotations

import argparse
from pathlib import Path

from bmocap_jax.stages import generate as driver


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "generate",
        help="text prompts -> motions with a trained generator and its tokenizer",
        description="Every --text x --n samples in one batched, jitted sampling call, decoded by "
        "the tokenizer and written to OUT: new_joint_vecs/ID.npy, new_joints/ID.npy, texts/, "
        "all.txt, bvh/ID.bvh, gifs/ID.gif and samples.json (docs/generator.md, 'Generating').",
    )
    p.add_argument(
        "--workdir",
        type=Path,
        required=True,
        help="a generator workdir, T2M-GPT's net_best_fid.pth or a converted T2M-GPT folder",
    )
    p.add_argument(
        "--tokenizer",
        type=Path,
        required=True,
        help="the tokenizer workdir the generator's tokens came from, or T2M-GPT's VQ-VAE "
        "(.pth or converted folder)",
    )
    p.add_argument(
        "--text",
        dest="prompts",
        action="append",
        required=True,
        metavar="PROMPT",
        help='a prompt, e.g. "a person jumps and spins" (repeatable)',
    )
    p.add_argument("--n", type=int, default=1, help="samples per prompt (default 1)")
    how = p.add_mutually_exclusive_group()
    how.add_argument(
        "--seed", type=int, default=0, help="seed of the categorical draws (default 0)"
    )
    how.add_argument(
        "--greedy", action="store_true", help="argmax instead of sampling (deterministic)"
    )
    p.add_argument(
        "--text-features-encoder",
        dest="encoder",
        choices=driver.ENCODER_KINDS,
        default=None,
        help="the text encoder (default: the one the generator workdir was trained with)",
    )
    p.add_argument(
        "--clip",
        type=Path,
        default=None,
        help="CLIP ViT-B/32 weights (ViT-B-32.pt or an open_clip state_dict) for CLIP features",
    )
    p.add_argument(
        "--meta",
        type=Path,
        default=None,
        help="T2M-GPT's meta folder (mean.npy, std.npy) for a T2M-GPT tokenizer without stats",
    )
    p.add_argument(
        "--n-head", type=int, default=None, help="heads of a T2M-GPT .pth (default embed/64)"
    )
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--no-bvh", action="store_true", help="write no BVH files")
    p.add_argument("--no-gif", action="store_true", help="write no GIFs")
    p.add_argument("--gif-stride", type=int, default=1, help="keep every n-th frame in GIFs")
    p.add_argument("--overwrite", action="store_true", help="write into an OUT with samples")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    generator = driver.load_generator_source(args.workdir, n_head=args.n_head)
    tokenizer = driver.load_tokenizer_source(args.tokenizer, meta=args.meta)
    driver.check_tokenizer(generator, tokenizer)
    encoder, info = driver.resolve_text_encoder(generator, args.encoder, args.clip)
    summary = driver.generate(
        generator,
        tokenizer,
        encoder,
        args.prompts,
        args.n,
        None if args.greedy else args.seed,
        args.greedy,
        args.out,
        encoder_info=info,
        bvh_files=not args.no_bvh,
        gifs=not args.no_gif,
        gif_stride=args.gif_stride,
        overwrite=args.overwrite,
        progress=not args.no_progress,
    )
    how = "greedy" if summary["greedy"] else f"seed {summary['seed']}"
    checked = "" if info["checked"] else " (not checkable against the generator's training)"
    print(
        f"wrote {len(summary['samples'])} samples ({len(summary['prompts'])} prompts x "
        f"{summary['n']}, {how}) to {args.out}; text features: {info['name']}{checked}"
    )
    for s in summary["samples"]:
        empty = " (END first: one code substituted)" if s["empty_substituted"] else ""
        print(f"  {s['id']}: {s['num_tokens']} tokens, {s['frames']} frames{empty}  {s['prompt']}")
    return 0
