"""Seeded, reproducible tokenizer sweeps: one experiment file, one results table.

An experiment file defines `get_config()` (the base TokenizerConfig) and `sweep()` (a list of
override dicts, e.g. {"model.num_codes": 4096, "data.ratio": "1:2"}). Each member runs in
WORKDIR/<name>-<hash of its overrides>, with an explicit seed stored in member.json; running the
sweep again resumes unfinished members and reproduces finished ones bit for bit (same machine).
Results (the reconstruction errors per evaluation split, utilisation, perplexity, code use
over training) are gathered in results.md/.csv/.json.
"""

from __future__ import annotations

import csv
import hashlib
import io as _io
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bmocap_jax import fileio
from bmocap_jax.configs import base as config_base
from bmocap_jax.configs.tokenizer import TokenizerConfig
from bmocap_jax.evaluation import reconstruction
from bmocap_jax.stages import tokenizer as driver


def load_experiment(path: str | Path):
    return config_base.load_python_file(path, "sweep", ["get_config", "sweep"])


def member_name(overrides: dict) -> str:
    text = json.dumps(overrides, sort_keys=True)
    short = "-".join(
        f"{k.split('.')[-1]}{v}".replace(":", "to") for k, v in sorted(overrides.items())
    )
    return f"{short}-{hashlib.sha256(text.encode()).hexdigest()[:8]}"


def member_config(
    base: TokenizerConfig, overrides: dict, extra: Sequence[str] = ()
) -> TokenizerConfig:
    items = [
        f"{k}={json.dumps(v) if isinstance(v, (list, tuple)) else v}" for k, v in overrides.items()
    ]
    return config_base.apply_overrides(base, [*extra, *items])


def run_sweep(
    experiment: str | Path,
    workdir: str | Path,
    real_root: str | Path,
    synthetic_root: str | Path | None,
    eval_splits: Sequence[str] = ("test",),
    extra_overrides: Sequence[str] = (),
    only: Sequence[int] | None = None,
    progress: bool = True,
) -> list[dict]:
    module = load_experiment(experiment)
    base = module.get_config()
    members = list(module.sweep())
    workdir = Path(workdir)
    rows = []
    for index, overrides in enumerate(members):
        if only is not None and index not in only:
            continue
        cfg = member_config(base, overrides, extra_overrides)
        name = member_name(overrides)
        mdir = workdir / name
        mdir.mkdir(parents=True, exist_ok=True)
        fileio.write_json(
            mdir / "member.json",
            {
                "index": index,
                "overrides": overrides,
                "seed": cfg.run.seed,
                "extra_overrides": list(extra_overrides),
                "experiment": str(experiment),
            },
        )
        if progress:
            print(f"[{index + 1}/{len(members)}] {name}")
        uses_synthetic = cfg.data.ratio.split(":")[1].strip() != "0"
        train = driver.train(
            cfg, mdir, real_root, synthetic_root if uses_synthetic else None, progress=progress
        )
        tokenizer = driver.load_tokenizer(mdir)
        row = {"member": name, **{k: v for k, v in overrides.items()}, "seed": cfg.run.seed,
               "steps": train["steps"], "final_loss": train["last"].get("loss")}
        for split in eval_splits:
            result = driver.evaluate(tokenizer, real_root, split)
            fileio.write_json(mdir / f"eval_{split}.json", result)
            for key in (*reconstruction.ERROR_NAMES, "utilization", "perplexity"):
                row[f"{key}[{split}]"] = result[key]
        row.update(codebook_history(mdir))
        rows.append(row)
    write_results(workdir, rows)
    return rows


def _codebook_log(workdir: Path) -> list[dict]:
    from bmocap_jax.infra.logging import read_jsonl

    log_path = workdir / driver.LOG
    return [r for r in read_jsonl(log_path) if "active_codes" in r] if log_path.is_file() else []


def write_codebook_figure(workdir: Path, rows: list[dict]) -> Path | None:
    """WORKDIR/codebook_use.png: active codes over training, one line per member."""
    from bmocap_jax.viz.curves import curves_figure

    series = {}
    for r in rows:
        log = _codebook_log(workdir / r["member"])
        if log:
            series[r["member"]] = ([e["step"] for e in log], [e["active_codes"] for e in log])
    if not series:
        return None
    fig = curves_figure(series, "active codes (EMA count >= reset threshold)",
                        "Codebook use over training")
    path = workdir / "codebook_use.png"
    with fileio.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    return path


def codebook_history(workdir: Path) -> dict:
    """Code use over a training run, from its log.jsonl: the active codes (EMA count at or above
    the reset threshold) at the end, and the mean and last logged number of dead codes reset."""
    log = _codebook_log(workdir)
    if not log:
        return {}
    resets = [float(r["dead_codes_reset"]) for r in log]
    return {
        "active_codes[train]": float(log[-1]["active_codes"]),
        "dead_codes_reset_mean[train]": float(np.mean(resets)),
        "dead_codes_reset_last[train]": resets[-1],
    }


def write_results(workdir: Path, rows: list[dict]) -> None:
    if not rows:
        return
    keys = list(dict.fromkeys(k for r in rows for k in r))
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        cells = [f"{r[k]:.4g}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys]
        lines.append("| " + " | ".join(cells) + " |")
    fileio.write_text(workdir / "results.md", "\n".join(lines) + "\n")
    buf = _io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    fileio.write_text(workdir / "results.csv", buf.getvalue())
    fileio.write_json(workdir / "results.json", rows)
    write_codebook_figure(workdir, rows)
