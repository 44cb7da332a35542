"""`bmocap generate`: prompts -> motions (features, joints, BVH, GIF) with a trained generator."""

from __future__ import annotations

import argparse
from pathlib import Path

from bmocap_jax.cli.arguments import (
    add_generation_arguments,
    add_sample_file_arguments,
    generation_models,
)
from bmocap_jax.stages import generate as driver


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "generate",
        help="text prompts -> motions with a trained generator and its tokenizer",
        description="Every --text x --n samples in one batched, jitted sampling call, decoded by "
        "the tokenizer and written to OUT: new_joint_vecs/ID.npy, new_joints/ID.npy, texts/, "
        "all.txt, bvh/ID.bvh, gifs/ID.gif and samples.json (docs/generator.md, 'Generating').",
    )
    add_generation_arguments(p)
    p.add_argument(
        "--text",
        dest="prompts",
        action="append",
        required=True,
        metavar="PROMPT",
        help='a prompt, e.g. "a person jumps and spins" (repeatable)',
    )
    p.add_argument("--out", type=Path, required=True, help="output folder")
    add_sample_file_arguments(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    generator, tokenizer, encoder, info = generation_models(args)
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
