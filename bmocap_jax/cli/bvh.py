"""`bmocap import-bvh` and `bmocap export-bvh`: BVH files <-> the HumanML3D dataset layout."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bmocap_jax.data import bvh as bvh_io
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import io
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.features import humanml3d as codec

RAW_JOINTS_DIR = "joints"  # as HumanML3D: mapped joints at 20 fps before processing
REPORT_JSON = "report.json"
REPORT_MD = "report.md"


def register(sub: argparse._SubParsersAction) -> None:
    imp = sub.add_parser(
        "import-bvh",
        help="BVH files or folders -> a HumanML3D-layout dataset (new_joints, new_joint_vecs, ...)",
        description="Import BVH motion capture into the HumanML3D layout: joint mapping to the 22 "
        "HumanML3D joints, metres, Y up, 20 fps (SLERP), then the 263-dim features. Writes "
        "new_joints/, new_joint_vecs/, joints/ (mapped joints before processing), SPLIT.txt, "
        "texts/ (with --captions), groups.csv (with --group), report.json and report.md.",
    )
    imp.add_argument("inputs", nargs="+", type=Path, metavar="FILES_OR_DIRS")
    imp.add_argument(
        "--out", type=Path, required=True, help="dataset folder (created; existing clips are kept)"
    )
    imp.add_argument(
        "--map", type=Path, default=None, help="JSON joint map {target joint: source joint}"
    )
    imp.add_argument(
        "--skeleton",
        default="auto",
        choices=("auto", "heuristic", *bvh_io.BUILTIN_MAPS),
        help="built-in joint map to use (default: detected from the joint names)",
    )
    imp.add_argument(
        "--group", default=None, help="group name written to groups.csv for every clip"
    )
    imp.add_argument(
        "--captions",
        type=Path,
        default=None,
        help="captions: JSON {id: text or [texts]} or text lines 'ID<TAB>caption'",
    )
    imp.add_argument(
        "--units",
        default="auto",
        help="auto (from the leg length), m, cm, mm, inch, cmu, or metres per unit",
    )
    imp.add_argument("--up", default="auto", help="up axis of the files: auto, +y, +z, -z, ...")
    imp.add_argument(
        "--positions",
        default="auto",
        choices=("auto", "replace", "add"),
        help="how position channels combine with OFFSETs (default: guessed per file)",
    )
    imp.add_argument("--split", default="all", help="split file to write the IDs to (default: all)")
    imp.add_argument(
        "--fps", type=float, default=bvh_io.TARGET_FPS, help="output frame rate (default 20)"
    )
    imp.add_argument("--mode", choices=codec.MODES, default="reference", help="feature codec mode")
    imp.set_defaults(func=run_import)

    exp = sub.add_parser("export-bvh", help="joints (T,22,3) or features (T,263) .npy -> BVH file")
    exp.add_argument("motion", type=Path, metavar="JOINTS_OR_FEATURES.npy")
    exp.add_argument("out", type=Path, metavar="OUT.bvh")
    exp.add_argument("--fps", type=float, default=bvh_io.TARGET_FPS)
    exp.add_argument(
        "--units", choices=tuple(bvh_io.UNITS), default="m", help="BVH length unit (default m)"
    )
    exp.add_argument(
        "--order", default="ZYX", help="Euler channel order of the joints (default ZYX)"
    )
    exp.add_argument(
        "--root-order", default="YXZ", help="Euler channel order of the root (default YXZ)"
    )
    exp.set_defaults(func=run_export)


# ----------------------------------------------------------------------------------------------
# import-bvh
# ----------------------------------------------------------------------------------------------


def find_bvh_files(inputs: Sequence[Path]) -> list[Path]:
    """BVH files named directly or found (recursively) in folders, in a stable order."""
    files: list[Path] = []
    for item in inputs:
        if item.is_dir():
            found = sorted(p for p in item.rglob("*") if p.is_file() and p.suffix.lower() == ".bvh")
            if not found:
                raise DataError(f"{item}: no .bvh files in this folder")
            files += found
        elif item.is_file():
            files.append(item)
        else:
            raise DataError(f"{item}: no such file or folder")
    seen, unique = set(), []
    for f in files:
        key = f.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(f)
    return unique


def clip_ids(files: Sequence[Path]) -> list[str]:
    """File stems; stems used twice get their parent folder's name in front."""
    stems = [f.stem for f in files]
    ids = [f"{f.parent.name}_{f.stem}" if stems.count(f.stem) > 1 else f.stem for f in files]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise DataError(f"several input files give the clip IDs {dup}; rename them")
    return ids


def read_caption_file(path: Path) -> dict[str, list[str]]:
    """{id: [caption, ...]} from JSON {id: text | [texts]} or lines 'ID<TAB>caption' ('ID caption')."""
    if not path.is_file():
        raise DataError(f"{path}: captions file not found")
    text = path.read_text(encoding="utf-8")
    out: dict[str, list[str]] = {}
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise DataError(f"{path}: not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise DataError(f"{path}: expected a JSON object {{clip id: caption or [captions]}}")
        for key, value in data.items():
            values = [value] if isinstance(value, str) else value
            if not isinstance(values, list) or not all(
                isinstance(v, str) and v.strip() for v in values
            ):
                raise DataError(
                    f"{path}: captions of {key!r} must be a non-empty string or list of strings"
                )
            out[str(key)] = [v.strip() for v in values]
        return out
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        key, sep, caption = line.partition("\t") if "\t" in line else line.strip().partition(" ")
        if not sep or not caption.strip():
            raise DataError(f"{path}, line {lineno}: expected 'ID<TAB>caption'")
        out.setdefault(key.strip(), []).append(caption.strip())
    return out


def _units_arg(value: str) -> str | float:
    if value == "auto" or value in bvh_io.UNITS:
        return value
    try:
        return float(value)
    except ValueError:
        raise ConfigError(
            f"--units {value!r}: use auto, {', '.join(bvh_io.UNITS)} or metres per unit"
        ) from None


def _merge_ids(existing: list[str], new: Sequence[str]) -> list[str]:
    """Existing IDs, then the new ones not already listed (order kept)."""
    out = list(existing)
    seen = set(out)
    for i in new:
        if i not in seen:
            seen.add(i)
            out.append(i)
    return out


def run_import(args: argparse.Namespace) -> int:
    files = find_bvh_files(args.inputs)
    ids = clip_ids(files)
    captions = read_caption_file(args.captions) if args.captions else {}
    units = _units_arg(args.units)
    if args.up != "auto" and args.up not in bvh_io.UP_AXES:
        raise ConfigError(f"--up {args.up!r}: use auto or one of {', '.join(bvh_io.UP_AXES)}")
    joint_map = bvh_io.load_joint_map(args.map) if args.map else None
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    reports: dict[str, dict] = {}
    failed: dict[str, str] = {}
    frames = 0
    start = time.perf_counter()
    for path, clip_id in tqdm(list(zip(files, ids)), desc="import-bvh", unit="file"):
        t0 = time.perf_counter()
        try:
            result = bvh_io.import_bvh(
                path,
                joint_map=joint_map,
                skeleton=args.skeleton,
                units=units,
                up=args.up,
                fps=args.fps,
                positions=args.positions,
                mode=args.mode,
                name=clip_id,
            )
        except DataError as exc:
            failed[str(path)] = str(exc)
            tqdm.write(f"import-bvh: skipped {path}: {exc}")
            continue
        report = result.report
        caps = [layout.Caption(c) for c in captions.get(clip_id, [])]
        if captions and not caps:
            report["warnings"].append("no caption for this clip in the captions file")
        layout.write_clip(
            out, clip_id, joints=result.new_joints, features=result.features, captions=caps
        )
        io.save_npy(out / RAW_JOINTS_DIR / f"{clip_id}.npy", result.joints)
        report["captions"] = len(caps)
        report["group"] = args.group
        report["seconds"] = round(time.perf_counter() - t0, 3)
        reports[clip_id] = report
        frames += report["source_frames"]
    elapsed = time.perf_counter() - start
    if not reports:
        raise DataError(
            f"no clip imported ({len(failed)} failed); first error: {next(iter(failed.values()), '')}"
        )
    unused = sorted(set(captions) - set(reports))
    _write_layout(out, args.split, list(reports), args.group)
    summary = {
        "clips": len(reports),
        "failed": len(failed),
        "source_frames": frames,
        "seconds": round(elapsed, 2),
        "source_frames_per_second": round(frames / max(elapsed, 1e-9), 1),
        "captions_without_clip": unused,
        "split": args.split,
    }
    _write_reports(out, reports, failed, summary)
    print(
        f"imported {len(reports)} clip(s) into {out} ({frames} source frames in {elapsed:.1f} s, "
        f"{summary['source_frames_per_second']:.0f} frames/s); {len(failed)} failed; see {out / REPORT_MD}"
    )
    return 1 if failed else 0


def _write_layout(out: Path, split: str, ids: list[str], group: str | None) -> None:
    existing = layout.read_split(out, split) if (out / f"{split}.txt").is_file() else []
    layout.write_split(out, split, _merge_ids(existing, ids))
    if group is not None:
        groups = layout.read_groups(out)
        groups.update({i: group for i in ids})
        layout.write_groups(out, groups)


def _write_reports(
    out: Path, reports: dict[str, dict], failed: dict[str, str], summary: dict
) -> None:
    path = out / REPORT_JSON
    previous: dict = {}
    if path.is_file():
        try:
            previous = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            previous = {}
    clips = dict(previous.get("clips", {}))
    clips.update(reports)
    data = {"clips": clips, "failed": failed, "last_run": summary}
    io.write_json(path, data)
    io.write_text(out / REPORT_MD, report_markdown(clips, failed, summary))


def report_markdown(clips: dict[str, dict], failed: dict[str, str], summary: dict) -> str:
    """A readable report: one row per clip, the joint map per skeleton, warnings, failures."""
    lines = ["# BVH import report", ""]
    lines.append(
        f"Last run: {summary['clips']} clip(s) imported, {summary['failed']} failed, "
        f"{summary['source_frames']} source frames in {summary['seconds']} s "
        f"({summary['source_frames_per_second']} frames/s). Split file: `{summary['split']}.txt`."
    )
    lines += [
        "",
        "| id | file | skeleton | source frames | fps | duration (s) | frames @20fps | units | up | "
        "leg (m) | max bone error (m) | warnings |",
        "|" + "---|" * 12,
    ]
    for cid, r in clips.items():
        lines.append(
            f"| {cid} | {Path(r['file']).name} | {r['skeleton']} | {r['source_frames']} | {r['fps_used']:g} | "
            f"{r['duration_s']} | {r['frames']} | {r['units']} | {r['up_axis']} | {r['leg_length_m']} | "
            f"{r['bone_length_error_m']:.1e} | {len(r['warnings'])} |"
        )
    maps: dict[str, tuple[list[str], dict]] = {}
    for cid, r in clips.items():
        key = json.dumps(r["mapping"], sort_keys=True)
        maps.setdefault(key, ([], r["mapping"]))[0].append(cid)
    for clip_list, mapping in maps.values():
        lines += [
            "",
            f"## Joint mapping for {', '.join(clip_list)}",
            "",
            "| target joint | source | how |",
            "|---|---|---|",
        ]
        for target, src in mapping.items():
            how = src["how"] + (" (placed)" if src.get("placed") and src["how"] != "placed" else "")
            lines.append(f"| {target} | {src['source']} | {how} |")
    warn = [(cid, w) for cid, r in clips.items() for w in r["warnings"]]
    if warn:
        lines += ["", "## Warnings", ""] + [f"- {cid}: {w}" for cid, w in warn]
    if failed:
        lines += ["", "## Failed files", ""] + [f"- {p}: {why}" for p, why in failed.items()]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# export-bvh
# ----------------------------------------------------------------------------------------------


def load_motion(path: Path) -> np.ndarray:
    """A .npy of joints (T, 22, 3) or features (T, 263), validated."""
    arr = layout.load_npy(path)
    if arr.ndim == 2:
        return layout.validate_features(arr, str(path))
    if arr.ndim == 3:
        return layout.validate_joints(arr, str(path), min_frames=1)
    raise DataError(
        f"{path}: shape {arr.shape}, expected joints (T, 22, 3) or features (T, {codec.FEATURE_DIM})"
    )


def run_export(args: argparse.Namespace) -> int:
    motion = load_motion(args.motion)
    text = bvh_io.export_bvh(
        motion,
        fps=args.fps,
        units=args.units,
        order=args.order,
        root_order=args.root_order,
        where=str(args.motion),
    )
    bvh_io.write_bvh(args.out, text)
    kind = "features" if motion.ndim == 2 else "joints"
    print(
        f"wrote {args.out}: {motion.shape[0]} frames from {kind} {motion.shape} at {args.fps:g} fps"
    )
    return 0
