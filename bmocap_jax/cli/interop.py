"""`bmocap import-t2mgpt`: convert T2M-GPT's released PyTorch weights once into a torch-free folder.

    bmocap import-t2mgpt [--vq net_last.pth] [--trans net_best_fid.pth]
                         [--evaluator finest.tar --glove GLOVE_DIR] [--meta META_DIR]
                         [--n-head N] --out DIR

Reading the .pth/.tar files needs torch (pip install 'bmocap_jax[torch]'); the folder it writes
does not. Every input is read and checked before anything is written.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    cmd = sub.add_parser(
        "import-t2mgpt",
        help="T2M-GPT checkpoints (VQ-VAE, transformer, evaluator) -> a torch-free folder",
        description="Convert T2M-GPT's PyTorch checkpoints into safetensors + JSON "
        "(see docs/interop.md). Parts already in --out and not given again are kept.",
    )
    cmd.add_argument(
        "--vq",
        type=Path,
        default=None,
        help="VQ-VAE checkpoint {'net': ...}, e.g. VQVAE/net_last.pth",
    )
    cmd.add_argument(
        "--trans",
        type=Path,
        default=None,
        help="transformer checkpoint {'trans': ...}, "
        "e.g. VQTransformer_corruption05/net_best_fid.pth",
    )
    cmd.add_argument(
        "--evaluator",
        type=Path,
        default=None,
        help="the T2M evaluator, checkpoints/t2m/text_mot_match/model/finest.tar (needs --glove)",
    )
    cmd.add_argument("--glove", type=Path, default=None,
                     help="folder with our_vab_data.npy, our_vab_words.pkl, our_vab_idx.pkl")
    cmd.add_argument("--meta", type=Path, default=None,
                     help="folder with T2M-GPT's mean.npy/std.npy "
                          "(checkpoints/t2m/VQVAEV3_CB1024_CMT_H1024_NRES3/meta)")
    cmd.add_argument(
        "--n-head",
        type=int,
        default=None,
        help="transformer heads (not visible in the weights; "
        "default embed_dim // 64: 16 for E = 1024)",
    )
    cmd.add_argument("--out", type=Path, required=True, help="output folder")
    cmd.set_defaults(func=run_import)


def run_import(args: argparse.Namespace) -> int:
    from bmocap_jax.interop import t2mgpt

    manifest = t2mgpt.convert(
        args.out,
        vq=args.vq,
        trans=args.trans,
        evaluator=args.evaluator,
        glove=args.glove,
        meta=args.meta,
        n_head=args.n_head,
    )
    print(f"wrote {args.out} (torch-free T2M-GPT folder)")
    if manifest.get("vqvae"):
        m = manifest["vqvae"]["model"]
        print(
            f"  vqvae: K {m['num_codes']}, code_dim {m['code_dim']}, width {m['width']}, "
            f"down_t {m['down_t']}, "
            f"depth {m['depth']} (from {manifest['vqvae']['source']['file']})"
        )
    if manifest.get("transformer"):
        m = manifest["transformer"]["model"]
        print(
            f"  transformer: K {m['num_codes']}, E {m['embed_dim']}, block {m['block_size']}, "
            f"{m['num_layers']} + {m['num_layers']} layers, {m['n_head']} heads "
            f"({manifest['transformer']['assumed']['n_head']}; "
            f"from {manifest['transformer']['source']['file']})"
        )
    if manifest.get("normalizer"):
        print(f"  normalizer: {manifest['normalizer']['source']}")
    if manifest.get("evaluator"):
        print(f"  evaluator: {args.out / manifest['evaluator']['folder']}")
    return 0
