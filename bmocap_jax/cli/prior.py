"""`bmocap prior check`: the Akhter & Black validity check on poses from a .npy file.

    bmocap prior check POSES.npy --skeleton akhter17 --prior-dir DIR --out FLAGS.npy
        POSES (N, 3, 17) or (3, 17): the prior's own joint order, rows x, y, z -> (N, 16) bool
    bmocap prior check JOINTS.npy --skeleton humanml22 --prior-dir DIR --out FLAGS.npy
        JOINTS (N, 22, 3) poses or a (T, 22, 3) clip -> (N, 13) bool flags for B0..B12
        [--check-mode calibrated|uncalibrated|no-feet] (default calibrated: the SMPL knee
        calibration; docs/synthesis.md#knee-calibration-and-check-modes)
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bmocap_jax.cli.arguments import add_prior_arguments, prior_from_args
from bmocap_jax.stages import pose_prior
from bmocap_jax.synthesis import prior as prior_lib


def register(sub: argparse._SubParsersAction) -> None:
    group = sub.add_parser("prior", help="the Akhter & Black pose prior")
    cmds = group.add_subparsers(dest="prior_command", metavar="ACTION")
    cmds.required = True
    check = cmds.add_parser("check", help="per-bone validity flags of poses in a .npy file")
    check.add_argument(
        "poses", type=Path, help="(N,3,17) akhter17 poses or (N,22,3) HumanML3D joints"
    )
    check.add_argument("--skeleton", choices=pose_prior.SKELETONS, required=True)
    check.add_argument(
        "--out", type=Path, required=True, help="where to write the bool flags (.npy)"
    )
    check.add_argument("--collar-rule", choices=prior_lib.COLLAR_RULES, default="valid",
                       help="humanml22: how B1/B4 (collar->shoulder) are judged (default: valid)")
    check.add_argument("--check-mode", choices=prior_lib.CHECK_MODES,
                       default=prior_lib.DEFAULT_CHECK_MODE,
                       help="humanml22: how the legs are judged: calibrated (the HumanML3D knee "
                       "calibration, default), uncalibrated, or no-feet (feet not checked)")
    check.add_argument("--head-bone", choices=prior_lib.HEAD_BONES, default="neck",
                       help="humanml22: test neck->head (default) or spine3->head")
    add_prior_arguments(check)
    check.set_defaults(func=run_check)


def run_check(args: argparse.Namespace) -> int:
    prior = prior_lib.with_check_mode(prior_from_args(args), args.check_mode)
    report = pose_prior.check_pose_file(
        args.poses, args.out, args.skeleton, prior, args.collar_rule, args.head_bone
    )
    if args.skeleton == "akhter17":
        print(f"wrote {args.out}: flags {report['flags_shape']} ({prior.name}); "
              f"all 16 valid in {100 * report['all_valid']:.1f}% of poses")
        for name, share in report["bones"].items():
            print(f"  {name:8s} {100 * share:6.1f}% valid")
        return 0
    offsets = "/".join(f"{v:.1f}" for v in report["knee_offset_deg"])
    knees = f", knee offsets R/L {offsets} deg" if args.check_mode == "calibrated" else ""
    print(
        f"wrote {args.out}: flags {report['flags_shape']} for B0..B12 ({prior.name}, "
        f"check mode: {args.check_mode}{knees}, collars: {args.collar_rule}, "
        f"head: {args.head_bone})"
    )
    print("score histogram (valid bones of 13):")
    for s, count in enumerate(report["histogram"]):
        print(f"  {s:2d}: {count}")
    print(f"13/13 in {100 * report['all_valid']:.1f}% of poses")
    for name, share in report["bones"].items():
        print(f"  {name:21s} {100 * share:6.1f}% valid")
    return 0
