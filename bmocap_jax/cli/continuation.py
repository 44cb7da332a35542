"""`bmocap continue`: continue a motion's first frames with a trained generator, or benchmark
continuation over a split (docs/generator.md, "Continuing a motion")."""

from __future__ import annotations

import argparse
from pathlib import Path

from bmocap_jax.cli.arguments import (
    add_generation_arguments,
    add_sample_file_arguments,
    generation_models,
)
from bmocap_jax.errors import ConfigError
from bmocap_jax.stages import continuation as driver


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "continue",
        help="continue a motion's first frames with a trained generator (or benchmark it)",
        description="--motion CLIP.npy: tokenize its first --prefix-frames frames, let the "
        "generator continue the codes, decode prefix + continuation and keep the real prefix; "
        "written to OUT like 'bmocap generate' plus continuation.json. --data DATA --evaluator "
        "E: the benchmark over a split (FID, R-precision, MM-Dist, Diversity with 95%% "
        "intervals, and the velocity jump at the seam against the real clips').",
    )
    add_generation_arguments(p)
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--motion", type=Path, help="a (T, 263) HumanML3D feature file")
    what.add_argument("--data", type=Path, help="a HumanML3D-layout folder (benchmark mode)")
    p.add_argument(
        "--prefix-frames",
        type=int,
        required=True,
        help="real frames kept and continued (a multiple of the tokenizer's 4 frames per token)",
    )
    p.add_argument(
        "--text",
        default=None,
        help="the caption that conditions the continuation (default: the clip's own first "
        "caption when it sits in a HumanML3D folder, else the empty text)",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder (benchmark: a JSON)")
    add_sample_file_arguments(p)
    bench = p.add_argument_group("benchmark mode (--data)")
    bench.add_argument("--evaluator", type=Path, help="a text-motion evaluator folder")
    bench.add_argument("--split", default="test")
    bench.add_argument("--repeats", type=int, default=20)
    bench.add_argument("--batch-size", type=int, default=32)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.data is not None:
        return run_benchmark(args)
    generator, tokenizer, encoder, info = generation_models(args)
    summary = driver.continue_motion(
        generator,
        tokenizer,
        encoder,
        args.motion,
        args.prefix_frames,
        args.text,
        args.n,
        None if args.greedy else args.seed,
        args.greedy,
        args.out,
        encoder_info=info,
        bvh_files=not args.no_bvh,
        gifs=not args.no_gif,
        gif_stride=args.gif_stride,
        overwrite=args.overwrite,
    )
    how = "greedy" if summary["greedy"] else f"seed {summary['seed']}"
    print(
        f"continued {summary['prefix_frames']} of {summary['motion_frames']} frames of "
        f"{args.motion} {summary['n']} times ({how}) into {args.out}; text: "
        f"{summary['text']!r} ({summary['text_source']})"
    )
    print(f"  real clip's velocity jump at frame {summary['prefix_frames']}: "
          f"{summary['real_seam_jump_m_s']:.3f} m/s")
    for s in summary["samples"]:
        print(
            f"  {s['id']}: +{s['new_tokens']} tokens, {s['frames']} frames, seam jump "
            f"{s['seam_jump_m_s']:.3f} m/s"
        )
    return 0


def run_benchmark(args: argparse.Namespace) -> int:
    from bmocap_jax import fileio
    from bmocap_jax.evaluation import protocol
    from bmocap_jax.interop.t2m_evaluator import load_evaluator

    if args.evaluator is None:
        raise ConfigError("the benchmark (--data) needs --evaluator E (a text-motion evaluator)")
    if args.greedy or args.n != 1:
        raise ConfigError(
            "the benchmark draws one categorical continuation per item and repeat (T2M-GPT's "
            "protocol): drop --greedy / --n"
        )
    if args.repeats < 1:
        raise ConfigError(f"--repeats must be at least 1, got {args.repeats}")
    generator, tokenizer, encoder, _ = generation_models(args)
    results = driver.evaluate_continuation(
        generator,
        tokenizer,
        encoder,
        load_evaluator(args.evaluator),
        args.data,
        args.prefix_frames,
        args.split,
        repeats=args.repeats,
        seed=args.seed,
        batch_size=args.batch_size,
        progress=True,
    )
    seam = results["seam"]
    print(protocol.markdown_table(results, pred_name="Continued"))
    print(
        f"\nvelocity jump at the seam (frame {seam['prefix_frames']}): continued "
        f"{seam['generated_jump_m_s']:.3f} m/s, real {seam['real_jump_m_s']:.3f} m/s "
        f"(x{seam['ratio']:.2f}); {seam['no_continuation']} of {seam['samples']} samples "
        "ended at the prefix"
    )
    fileio.write_json(args.out, results)
    print(f"wrote {args.out}")
    return 0
