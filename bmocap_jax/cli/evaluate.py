"""`bmocap evaluator train|convert` and `bmocap eval motions`: the arguments of the text-motion
evaluator stage (`stages.evaluator`) and converter (`interop.t2m_evaluator`); examples in
docs/evaluation.md. Every random choice derives from --seed: the same seed, the same numbers.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bmocap_jax.cli.arguments import (
    add_distributed_arguments,
    non_negative_int,
    positive_int,
    start_distributed,
)


def register(sub: argparse._SubParsersAction) -> None:
    group = sub.add_parser("evaluator", help="train or convert the text-motion evaluator")
    cmds = group.add_subparsers(dest="evaluator_command", metavar="ACTION")
    cmds.required = True
    train = cmds.add_parser(
        "train", help="train an evaluator on a HumanML3D-layout dataset with captions"
    )
    train.add_argument(
        "--data", type=Path, required=True, help="dataset root (HumanML3D layout, texts/)"
    )
    train.add_argument(
        "--workdir", type=Path, required=True, help="run folder (resumed when it has checkpoints)"
    )
    train.add_argument(
        "--config",
        default="cpu_small",
        help="preset cpu_small (default) or paper, or an experiments/FILE.py defining get_config()",
    )
    train.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config field, e.g. --set model.dim_text_hidden=64 (repeatable)",
    )
    train.add_argument(
        "--steps",
        type=non_negative_int,
        default=None,
        help="co-embedding steps (config field 'steps', >= 0)",
    )
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--quiet", action="store_true", help="no progress bar")
    add_distributed_arguments(train)
    train.set_defaults(func=run_train)

    conv = cmds.add_parser(
        "convert", help="official finest.tar + GloVe -> a torch-free evaluator folder"
    )
    conv.add_argument(
        "--checkpoint",
        type=Path,
        required=True,
        help="checkpoints/t2m/text_mot_match/model/finest.tar",
    )
    conv.add_argument(
        "--glove",
        type=Path,
        required=True,
        help="folder with our_vab_data.npy, our_vab_words.pkl, our_vab_idx.pkl",
    )
    conv.add_argument(
        "--meta",
        type=Path,
        default=None,
        help="folder with the evaluator's mean.npy/std.npy "
        "(e.g. checkpoints/t2m/Comp_v6_KLD01/meta)",
    )
    conv.add_argument("--out", type=Path, required=True)
    conv.set_defaults(func=run_convert)

    ev = sub.add_parser("eval", help="evaluate motions with a text-motion evaluator")
    ecmds = ev.add_subparsers(dest="eval_command", metavar="ACTION")
    ecmds.required = True
    mot = ecmds.add_parser(
        "motions", help="FID, R-precision, MM-Dist, Diversity (, MultiModality) with 95%% intervals"
    )
    mot.add_argument(
        "--evaluator", type=Path, required=True, help="evaluator folder (or a training workdir)"
    )
    mot.add_argument("--data", type=Path, required=True, help="ground-truth dataset root")
    mot.add_argument(
        "--pred",
        type=Path,
        default=None,
        help="predictions in the HumanML3D layout with the same ids (new_joint_vecs/ID.npy; "
        "optional mm/ID/K.npy for MultiModality); omitted: ground truth only",
    )
    mot.add_argument(
        "--pred-window",
        choices=("match", "full"),
        default="match",
        help="match: crop predictions like the ground truth (reconstructions, default); "
        "full: use each prediction whole (generations)",
    )
    mot.add_argument("--split", default="test")
    mot.add_argument(
        "--repeats",
        type=positive_int,
        default=20,
        help="repetitions of the protocol's random batching, >= 1 (default 20)",
    )
    mot.add_argument("--seed", type=int, default=0)
    mot.add_argument(
        "--out",
        type=Path,
        default=None,
        help="results JSON (a Markdown table is written beside it)",
    )
    mot.add_argument("--quiet", action="store_true")
    mot.set_defaults(func=run_eval)


def run_train(args: argparse.Namespace) -> int:
    from bmocap_jax.stages import evaluator as driver

    start_distributed(args)
    evaluator = driver.train_from_preset(
        args.data,
        args.workdir,
        args.config,
        args.overrides,
        steps=args.steps,
        seed=args.seed,
        progress=not args.quiet,
    )
    val = evaluator.meta.get("provenance", {}).get("validation", {})
    print(f"wrote {args.workdir / driver.EVALUATOR_DIR} (fingerprint {evaluator.fingerprint})")
    if val:
        print(
            f"validation ({val.get('val_split')}): top-1 {val['val_top1']:.3f}, "
            f"top-3 {val['val_top3']:.3f}, MM-Dist {val['val_mm_dist']:.3f} "
            f"(chance top-1 {1 / 32:.3f}, top-3 {3 / 32:.3f})"
        )
    return 0


def run_convert(args: argparse.Namespace) -> int:
    from bmocap_jax.interop.t2m_evaluator import convert_official

    out = convert_official(args.checkpoint, args.out, args.glove, args.meta)
    print(f"wrote {out} (torch-free evaluator folder)")
    if args.meta is None:
        print(
            "note: no --meta given; the folder has no normalisation statistics, so pass normalised "
            "features",
            file=sys.stderr,
        )
    return 0


def run_eval(args: argparse.Namespace) -> int:
    from bmocap_jax.stages import evaluator as driver

    _, table = driver.evaluate_motions(
        args.evaluator,
        args.data,
        args.pred,
        split=args.split,
        pred_window=args.pred_window,
        repeats=args.repeats,
        seed=args.seed,
        out=args.out,
        progress=not args.quiet,
    )
    if args.out is not None:
        print(f"wrote {args.out} and {args.out.with_suffix('.md')}")
    print(table)
    return 0
