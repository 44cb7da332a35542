"""`bmocap prior check`: run the Akhter & Black validity check on poses from a .npy file.

    bmocap prior check POSES.npy --skeleton akhter17 --prior-dir DIR --out FLAGS.npy
        POSES (N, 3, 17) or (3, 17): the prior's own joint order, rows x, y, z -> (N, 16) bool
    bmocap prior check JOINTS.npy --skeleton humanml22 --prior-dir DIR --out FLAGS.npy
        JOINTS (N, 22, 3) poses or a (T, 22, 3) clip -> (N, 13) bool flags for B0..B12, and the
        histogram of scores 0..13 is printed

The folder defaults to $BMOCAP_POSE_PRIOR_DIR; `--prior fallback` uses the built-in coarse cone
prior instead (never chosen silently).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from bmocap_jax.data import io
from bmocap_jax.data import pose_prior as prior_data
from bmocap_jax.data.humanml3d import load_npy
from bmocap_jax.errors import DataError
from bmocap_jax.synthesis import prior as prior_lib

SKELETONS = ("akhter17", "humanml22")
FOOT_JOINTS17 = (12, 16)


def add_prior_arguments(parser: argparse.ArgumentParser) -> None:
    """--prior and --prior-dir, shared with other commands that need the pose prior."""
    parser.add_argument("--prior", choices=prior_data.PRIOR_KINDS, default="akhter-black",
                        help="akhter-black: the .mat files (default); fallback: the built-in coarse "
                             "cone prior, NOT the Akhter & Black model")
    parser.add_argument("--prior-dir", type=Path, default=None,
                        help=f"folder with jointAngleModel_v2.mat and staticPose.mat (default: ${prior_data.ENV_VAR})")


def load_prior(args: argparse.Namespace) -> prior_lib.PosePrior:
    """The prior the arguments ask for; says so when it is the fallback."""
    prior = prior_data.resolve_prior(args.prior, args.prior_dir)
    if prior.name == prior_lib.FALLBACK:
        print("note: using the built-in fallback cone prior (--prior fallback), not Akhter & Black")
    return prior


def register(sub: argparse._SubParsersAction) -> None:
    group = sub.add_parser("prior", help="the Akhter & Black pose prior")
    cmds = group.add_subparsers(dest="prior_command", metavar="ACTION")
    cmds.required = True
    check = cmds.add_parser("check", help="per-bone validity flags of poses in a .npy file")
    check.add_argument("poses", type=Path, help="(N,3,17) akhter17 poses or (N,22,3) HumanML3D joints")
    check.add_argument("--skeleton", choices=SKELETONS, required=True)
    check.add_argument("--out", type=Path, required=True, help="where to write the bool flags (.npy)")
    check.add_argument("--collar-rule", choices=prior_lib.COLLAR_RULES, default="valid",
                       help="humanml22: how B1/B4 (collar->shoulder) are judged (default: valid)")
    check.add_argument("--head-bone", choices=prior_lib.HEAD_BONES, default="neck",
                       help="humanml22: test neck->head (default) or spine3->head")
    add_prior_arguments(check)
    check.set_defaults(func=run_check)


def _akhter_poses(arr: np.ndarray, where: str) -> np.ndarray:
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (3, prior_lib.NUM_PRIOR_JOINTS):
        raise DataError(f"{where}: shape {arr.shape}, expected (N, 3, 17) or (3, 17) (rows x, y, z; prior joint order)")
    if not np.issubdtype(arr.dtype, np.floating):
        raise DataError(f"{where}: dtype {arr.dtype}, expected floating point")
    if arr.shape[0] == 0:
        raise DataError(f"{where}: no poses")
    poses = np.swapaxes(arr, 1, 2)
    body = np.delete(poses, FOOT_JOINTS17, axis=1)
    if not np.isfinite(body).all():
        raise DataError(f"{where}: non-finite coordinates outside the feet (only joints 13 and 17, 1-based, may be NaN)")
    if np.isinf(poses).any():
        raise DataError(f"{where}: infinite coordinates")
    return poses


def _humanml_joints(arr: np.ndarray, where: str) -> np.ndarray:
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (22, 3):
        raise DataError(f"{where}: shape {arr.shape}, expected (N, 22, 3) poses or a (T, 22, 3) clip")
    if not np.issubdtype(arr.dtype, np.floating):
        raise DataError(f"{where}: dtype {arr.dtype}, expected floating point")
    if arr.shape[0] == 0:
        raise DataError(f"{where}: no poses")
    if not np.isfinite(arr).all():
        bad = np.flatnonzero(~np.isfinite(arr.reshape(arr.shape[0], -1)).all(1))
        raise DataError(f"{where}: non-finite values in {bad.size} poses (first: {bad[:5].tolist()})")
    return arr


def run_check(args: argparse.Namespace) -> int:
    arr = load_npy(args.poses)
    where = str(args.poses)
    prior = load_prior(args)
    if args.skeleton == "akhter17":
        poses = _akhter_poses(arr, where)
        flags = np.asarray(prior_lib.check_akhter17(prior, poses.astype(np.float32)))
        io.save_npy(args.out, flags)
        all_valid = flags.all(axis=1).mean() if len(flags) else float("nan")
        print(f"wrote {args.out}: flags {flags.shape} ({prior.name}); all 16 valid in {100 * all_valid:.1f}% of poses")
        for b, name in enumerate(prior_lib.BONE_NAMES):
            if b not in prior_lib.TORSO_BONES:
                print(f"  {name:8s} {100 * flags[:, b].mean():6.1f}% valid")
        return 0
    joints = _humanml_joints(arr, where)
    flags = np.asarray(prior_lib.check_humanml22(prior, joints.astype(np.float32),
                                                 collar_rule=args.collar_rule, head_bone=args.head_bone))
    io.save_npy(args.out, flags)
    scores = flags.sum(axis=1)
    hist = prior_lib.score_histogram(scores)
    print(f"wrote {args.out}: flags {flags.shape} for B0..B12 ({prior.name}, collars: {args.collar_rule}, head: {args.head_bone})")
    print("score histogram (valid bones of 13):")
    for s, count in enumerate(hist):
        print(f"  {s:2d}: {count}")
    print(f"13/13 in {100 * hist[-1] / max(len(scores), 1):.1f}% of poses")
    from bmocap_jax.skeleton.bones import LIMB_NAMES

    for b, name in enumerate(LIMB_NAMES):
        print(f"  B{b:<2d} {name:18s} {100 * flags[:, b].mean():6.1f}% valid")
    return 0
