"""`bmocap export-t2mgpt`: write a tokenizer (and generator) in T2M-GPT's own torch layout.

    bmocap export-t2mgpt --tokenizer T [--generator W] [--n-head N] --out DIR

T and W are training workdirs, folders converted by `bmocap import-t2mgpt`, exported folders or
T2M-GPT .pth files. DIR gets vqvae.pth ({'net': ...}), trans.pth ({'trans': ...}), mean.npy,
std.npy and config.json (T2M-GPT's constructor arguments). Writing .pth files needs torch
(pip install 'bmocap_jax[torch]').
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    cmd = sub.add_parser(
        "export-t2mgpt",
        help="a tokenizer (and generator) -> T2M-GPT's .pth layout + mean/std + config.json",
        description="Write models trained here in T2M-GPT's own torch layout, loadable with "
        "load_state_dict(strict=True) by T2M-GPT's HumanVQVAE and Text2Motion_Transformer "
        "(see docs/interop.md, 'Exporting to T2M-GPT'). Other files in --out are kept.",
    )
    cmd.add_argument("--tokenizer", type=Path, required=True,
                     help="a tokenizer workdir, converted or exported folder, or VQ .pth")
    cmd.add_argument("--generator", type=Path, default=None,
                     help="a generator workdir, converted or exported folder, or transformer .pth")
    cmd.add_argument("--n-head", type=int, default=None,
                     help="heads of a --generator .pth (default embed_dim // 64)")
    cmd.add_argument("--out", type=Path, required=True, help="output folder")
    cmd.set_defaults(func=run_export)


def run_export(args: argparse.Namespace) -> int:
    from bmocap_jax.stages import export

    config = export.export_t2mgpt(args.out, args.tokenizer, args.generator, n_head=args.n_head)
    vq = config["vqvae"]
    print(f"wrote {args.out} (T2M-GPT layout)")
    print(f"  vqvae.pth: K {vq['nb_code']}, code_dim {vq['code_dim']}, width {vq['width']}, "
          f"down_t {vq['down_t']}, depth {vq['depth']}, {vq['activation']} "
          f"(from {config['sources']['tokenizer']['kind']} {args.tokenizer})")
    if "transformer" in config:
        t = config["transformer"]
        print(f"  trans.pth: K {t['num_vq']}, E {t['embed_dim']}, block {t['block_size']}, "
              f"{t['num_layers']} + {t['num_layers']} layers, {t['n_head']} heads "
              f"(from {config['sources']['generator']['kind']} {args.generator})")
    print("  mean.npy, std.npy: the tokenizer's normalisation")
    print(f"  T2M-GPT options: {config['flags']}")
    for note in config.get("notes", []):
        print(f"  note: {note}")
    return 0
