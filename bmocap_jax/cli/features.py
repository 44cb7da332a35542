"""`bmocap features encode|decode`: joints <-> 263-dim HumanML3D features for .npy files."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from bmocap_jax import fileio
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.errors import DataError
from bmocap_jax.features import humanml3d as codec


def register(sub: argparse._SubParsersAction) -> None:
    group = sub.add_parser("features", help="encode joints to 263-dim features or decode them back")
    cmds = group.add_subparsers(dest="features_command", metavar="ACTION")
    cmds.required = True
    enc = cmds.add_parser("encode", help="JOINTS.npy (T,22,3) or (N,T,22,3) -> features (T-1,263)")
    enc.add_argument("joints", type=Path)
    enc.add_argument("out", type=Path)
    enc.add_argument(
        "--mode",
        choices=codec.MODES,
        default="reference",
        help="reference: as the released HumanML3D data (default); corrected: see README",
    )
    enc.set_defaults(func=run_encode)
    dec = cmds.add_parser("decode", help="FEATS.npy (T,263) or (N,T,263) -> joints (T,22,3)")
    dec.add_argument("features", type=Path)
    dec.add_argument("out", type=Path)
    dec.add_argument("--from", dest="source", choices=("ric", "rotations"), default="ric",
                     help="recover positions from the ric slice (default) or by FK of rot6d")
    dec.add_argument("--mode", choices=codec.MODES, default="reference",
                     help="rotation convention for --from rotations")
    dec.set_defaults(func=run_decode)


def run_encode(args: argparse.Namespace) -> int:
    joints = layout.validate_joints(layout.load_npy(args.joints), str(args.joints), min_frames=2)
    if joints.ndim == 3:
        feats = np.asarray(codec.encode(joints, mode=args.mode))
    else:
        lengths = np.full((joints.shape[0],), joints.shape[1], np.int32)
        feats, _ = codec.encode_batch(joints, lengths, mode=args.mode)
        feats = np.asarray(feats)
    fileio.save_npy(args.out, feats)
    print(f"wrote {args.out}: features {feats.shape} ({args.mode} mode)")
    return 0


def run_decode(args: argparse.Namespace) -> int:
    feats = layout.validate_features(layout.load_npy(args.features), str(args.features))
    if args.source == "ric":
        joints = np.asarray(codec.decode(feats))
    else:
        joints = np.asarray(codec.decode_rotations(feats, mode=args.mode))
    if not np.isfinite(joints).all():
        raise DataError(f"{args.features}: decoding produced non-finite joints")
    fileio.save_npy(args.out, joints)
    print(f"wrote {args.out}: joints {joints.shape}")
    return 0
