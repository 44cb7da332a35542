"""`bmocap text-features DATA --clip CKPT --out DIR` (or `--encoder hashed`): cache the text
features of every distinct caption of a dataset for the generator (docs/generator.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from bmocap_jax.stages import text_features as driver


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "text-features",
        help="encode every distinct caption of a dataset once (CLIP or the offline hashed encoder)",
    )
    p.add_argument("data", type=Path, help="dataset folder (HumanML3D layout, all.txt)")
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        help="cache folder: text_features.safetensors + index.json",
    )
    p.add_argument(
        "--clip",
        type=Path,
        default=None,
        help="CLIP ViT-B/32 weights: OpenAI's ViT-B-32.pt or an open_clip "
        "ViT-B-32-quickgelu state_dict (needs pip install 'bmocap_jax[clip]')",
    )
    p.add_argument(
        "--encoder",
        choices=driver.ENCODER_KINDS,
        default="clip",
        help="clip (default, needs --clip) or hashed: offline hashed words, not CLIP",
    )
    p.add_argument("--batch-size", type=int, default=32, help="CLIP batch (fixed, padded)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    encoder = driver.build_encoder(args.encoder, args.clip, args.batch_size)
    index = driver.write_text_features(args.data, args.out, encoder, progress=not args.no_progress)
    print(
        f"wrote {index['count']} caption features ({index['encoder']['name']}, "
        f"dim {index['encoder']['dim']}) from {index['clips']} clips to {args.out}"
    )
    return 0
