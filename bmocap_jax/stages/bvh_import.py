"""The `import-bvh` stage: BVH files or folders -> a HumanML3D-layout dataset with a report.

Each file is imported on its own: a failing one (any error, not only a malformed file) is
listed with its reason and skipped, never stopping the others. Splits, groups, report.json and
report.md are merged into what the dataset folder already holds, and written whatever happens
(also when every file fails, or the run is interrupted, for the clips done so far).
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from bmocap_jax import fileio
from bmocap_jax.data import bvh
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data.bvh.limits import positive_finite
from bmocap_jax.errors import BmocapError, DataError

RAW_JOINTS_DIR = "joints"  # as HumanML3D: mapped joints at 20 fps before processing
REPORT_JSON = "report.json"
REPORT_MD = "report.md"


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
    """{id: [caption, ...]} from JSON {id: text | [texts]} or lines 'ID<TAB>caption'.

    A text line without a tab splits at its first space.
    """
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


def _merge_ids(existing: list[str], new: Sequence[str]) -> list[str]:
    """Existing IDs, then the new ones not already listed (order kept)."""
    out = list(existing)
    seen = set(out)
    for i in new:
        if i not in seen:
            seen.add(i)
            out.append(i)
    return out


def import_bvh_files(
    inputs: Sequence[Path],
    out: Path,
    *,
    joint_map: Path | None = None,
    skeleton: str = "auto",
    group: str | None = None,
    captions: Path | None = None,
    units: str | float = "auto",
    up: str = "auto",
    positions: str = "auto",
    split: str = "all",
    fps: float = bvh.TARGET_FPS,
    mode: str = "reference",
    limits: bvh.BvhLimits | None = None,
    progress: bool = True,
) -> dict:
    """Import every BVH file of `inputs` into the dataset folder `out`; returns the run summary.

    The summary (also report.json's "last_run") counts imported and failed clips, source frames
    and seconds. `limits` bounds each file (`data.bvh.BvhLimits`; a file beyond them fails on
    its own). The reports are written even when no file could be imported, which then raises
    DataError; an interruption (Ctrl-C) writes the split and reports of the clips done so far.
    """
    fps = positive_finite(fps, "fps")
    limits = limits or bvh.DEFAULT_LIMITS
    files = find_bvh_files(inputs)
    ids = clip_ids(files)
    texts = read_caption_file(captions) if captions else {}
    mapping = bvh.load_joint_map(joint_map) if joint_map else None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    reports: dict[str, dict] = {}
    failed: dict[str, str] = {}
    frames = 0
    start = time.perf_counter()
    items = list(zip(files, ids))
    stopped: str | None = None
    done = 0
    try:
        for path, clip_id in tqdm(items, desc="import-bvh", unit="file", disable=not progress):
            t0 = time.perf_counter()
            try:
                result = bvh.import_bvh(
                    path,
                    joint_map=mapping,
                    skeleton=skeleton,
                    units=units,
                    up=up,
                    fps=fps,
                    positions=positions,
                    mode=mode,
                    name=clip_id,
                    limits=limits,
                )
            except BmocapError as exc:
                failed[str(path)] = str(exc)
                tqdm.write(f"import-bvh: skipped {path}: {exc}")
                done += 1
                continue
            except Exception as exc:  # noqa: BLE001 - one bad file never stops the others
                reason = f"{path}: unexpected {type(exc).__name__} while importing: {exc}"
                failed[str(path)] = reason[:2000]
                tqdm.write(f"import-bvh: skipped {reason[:500]}")
                done += 1
                continue
            report = result.report
            caps = [layout.Caption(c) for c in texts.get(clip_id, [])]
            if texts and not caps:
                report["warnings"].append("no caption for this clip in the captions file")
            layout.write_clip(
                out, clip_id, joints=result.new_joints, features=result.features, captions=caps
            )
            fileio.save_npy(out / RAW_JOINTS_DIR / f"{clip_id}.npy", result.joints)
            report["captions"] = len(caps)
            report["group"] = group
            report["seconds"] = round(time.perf_counter() - t0, 3)
            reports[clip_id] = report
            frames += report["source_frames"]
            done += 1
    except BaseException as exc:
        stopped = f"stopped after {done} of {len(items)} files by {type(exc).__name__}"
        raise
    finally:
        elapsed = time.perf_counter() - start
        summary = {
            "clips": len(reports),
            "failed": len(failed),
            "source_frames": frames,
            "seconds": round(elapsed, 2),
            "source_frames_per_second": round(frames / max(elapsed, 1e-9), 1),
            "captions_without_clip": sorted(set(texts) - set(reports)),
            "split": split,
        }
        if stopped:
            summary["stopped"] = stopped
        if reports:
            _write_layout(out, split, list(reports), group)
        _write_reports(out, reports, failed, summary)
    if not reports:
        raise DataError(
            f"no clip imported ({len(failed)} failed); "
            f"first error: {next(iter(failed.values()), '')}; see {out / REPORT_MD}"
        )
    return summary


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
    fileio.write_json(path, data)
    fileio.write_text(out / REPORT_MD, report_markdown(clips, failed, summary))


def report_markdown(clips: dict[str, dict], failed: dict[str, str], summary: dict) -> str:
    """A readable report: one row per clip, the joint map per skeleton, warnings, failures."""
    lines = ["# BVH import report", ""]
    lines.append(
        f"Last run: {summary['clips']} clip(s) imported, {summary['failed']} failed, "
        f"{summary['source_frames']} source frames in {summary['seconds']} s "
        f"({summary['source_frames_per_second']} frames/s). Split file: `{summary['split']}.txt`."
    )
    if summary.get("stopped"):
        lines += ["", f"**The run did not finish: {summary['stopped']}.**"]
    lines += [
        "",
        "| id | file | skeleton | source frames | fps | duration (s) | frames @20fps | units "
        "| up | leg (m) | max bone error (m) | warnings |",
        "|" + "---|" * 12,
    ]
    for cid, r in clips.items():
        lines.append(
            f"| {cid} | {Path(r['file']).name} | {r['skeleton']} | {r['source_frames']} | "
            f"{r['fps_used']:g} | {r['duration_s']} | {r['frames']} | {r['units']} | "
            f"{r['up_axis']} | {r['leg_length_m']} | {r['bone_length_error_m']:.1e} | "
            f"{len(r['warnings'])} |"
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
