"""`bmocap experiment report WORKDIR`: one table per finished experiment, ours beside the paper's.

Each experiment file's `rows(results)` gives {row: {metric: value or {"mean", "ci95"}}}; its
TARGETS the paper's numbers in the same shape. A table has one line per row and metric: our
value (with its 95% interval when repeated), the paper's, ours minus the paper's, and, for every
row but the BASELINE one, the change against the baseline row in our run and in the paper (the
claim a smaller scale can still check). WORKDIR/NAME/report.md and report.json, the figures the
file's `figures()` draws, and WORKDIR/report.md with every experiment. No times or paths go into
the tables: the same seed and config give the same bytes.
"""

from __future__ import annotations

import math
from pathlib import Path

from bmocap_jax import fileio
from bmocap_jax.errors import DataError
from bmocap_jax.stages import experiment as ex


def _value(v) -> tuple[float | None, float | None]:
    if isinstance(v, dict):
        return float(v["mean"]), float(v["ci95"])
    if v is None:
        return None, None
    return float(v), None


def _fmt(x: float | None, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if x != 0 and (abs(x) >= 1e4 or abs(x) < 1e-3):
        return f"{x:.3e}"
    return f"{x:.{digits}g}"


def _change(value: float | None, base: float | None) -> float | None:
    if value is None or base is None or base == 0:
        return None
    return (value - base) / abs(base)


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{x:+.1%}"


def baseline_row(module, row: str, members: list[str]) -> str | None:
    """The row `row` is compared with: the file's baseline_of(row), else its BASELINE (for the
    rows that are members; a 'real motion' row is not compared)."""
    if hasattr(module, "baseline_of"):
        return module.baseline_of(row)
    return getattr(module, "BASELINE", None) if row in members else None


def table_lines(module, rows: dict[str, dict], members: list[str]
                ) -> tuple[list[str], list[dict]]:
    """The Markdown lines and the JSON records of one experiment's table."""
    targets = module.TARGETS
    labels = getattr(module, "METRICS", {})
    lines = ["| row | metric | ours | ± 95% | paper | ours − paper | ours vs baseline | "
             "paper vs baseline |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    records = []
    for row, values in rows.items():
        for metric, raw in values.items():
            value, ci = _value(raw)
            paper, _ = _value(targets.get(row, {}).get(metric))
            diff = None if value is None or paper is None else value - paper
            ours_vs = paper_vs = None
            baseline = baseline_row(module, row, members)
            if baseline is not None and baseline != row:
                base_row, base_target = rows.get(baseline, {}), targets.get(baseline, {})
                ours_vs = _change(value, _value(base_row.get(metric))[0])
                paper_vs = _change(paper, _value(base_target.get(metric))[0])
            label = labels.get(metric, metric)
            lines.append(f"| {row} | {label} | {_fmt(value)} | {_fmt(ci, 2)} | {_fmt(paper)} | "
                         f"{_fmt(diff, 3)} | {_pct(ours_vs)} | {_pct(paper_vs)} |")
            records.append({"row": row, "metric": metric, "ours": value, "ci95": ci,
                            "paper": paper, "ours_minus_paper": diff,
                            "ours_vs_baseline": ours_vs, "paper_vs_baseline": paper_vs})
    return lines, records


def report_experiment(workdir: Path, name: str, experiments_dir: Path | None = None) -> dict:
    record, results = ex.member_results(workdir, name)
    path = Path(record["path"])
    if experiments_dir is not None:
        path = Path(experiments_dir) / record["file"]
    if not path.is_file():
        raise DataError(f"{workdir / name}: its experiment file {path} is gone; pass "
                        "--experiments DIR (the folder of experiments/*.py)")
    module = ex.load_experiment(path)
    rows = module.rows(results)
    names = [m for m, _ in record["members"]]
    lines, records = table_lines(module, rows, names)
    out = workdir / name
    figures = []
    if hasattr(module, "figures"):
        folders = {m: workdir / ex.JOBS_DIR / job for m, job in record["members"]}
        figures = [str(Path(p).relative_to(out)) for p in module.figures(results, out, folders)]
    scale = record["scale"]
    head = [f"## {module.TITLE}", "",
            f"Paper: {module.PAPER}. Scale `{scale['name']}`, seed {scale['seed']}. "
            f"Members: {', '.join(names)}.", ""]
    note = getattr(module, "NOTE", "")
    if note:
        head += [note.strip(), ""]
    text = head + lines + [""] + [f"![{f}]({f})" for f in figures] + ([""] if figures else [])
    fileio.write_text(out / "report.md", "\n".join(text) + "\n")
    data = {"name": name, "title": module.TITLE, "paper": module.PAPER, "scale": scale["name"],
            "seed": scale["seed"], "members": record["members"], "rows": rows,
            "table": records, "figures": figures}
    fileio.write_json(out / "report.json", data)
    return {"name": name, "lines": text, "figures": figures}


def finished_experiments(workdir: Path) -> list[str]:
    """Names of the experiments run in WORKDIR, in the paper's order (their files' ORDER)."""
    found = [(fileio.read_json(p).get("order", 99), p.parent.name)
             for p in Path(workdir).glob(f"*/{ex.EXPERIMENT_FILE}")]
    return [name for _, name in sorted(found)]


def write_report(workdir: str | Path, experiments_dir: Path | None = None) -> Path:
    workdir = Path(workdir)
    names = finished_experiments(workdir)
    if not names:
        raise DataError(f"{workdir}: no experiment has run here (no */{ex.EXPERIMENT_FILE}); "
                        "run 'bmocap experiment run FILE --workdir WORKDIR' first")
    lines = ["# Experiments", ""]
    for name in names:
        part = report_experiment(workdir, name, experiments_dir)
        lines += [line.replace("](", f"]({name}/") if line.startswith("![") else line
                  for line in part["lines"]]
    path = workdir / "report.md"
    fileio.write_text(path, "\n".join(lines) + "\n")
    return path


def save_figure(fig, path: Path) -> Path:
    with fileio.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100, metadata={"Software": None})
    return path


def bar_figure(series: dict[str, dict[str, float]], ylabel: str, title: str):
    """Grouped bars: one group per category, one bar per series (matplotlib Figure)."""
    import numpy as np
    from matplotlib.figure import Figure

    categories = list(dict.fromkeys(c for v in series.values() for c in v))
    fig = Figure(figsize=(max(6, 0.9 * len(categories) + 2), 4), constrained_layout=True)
    ax = fig.add_subplot()
    width = 0.8 / max(len(series), 1)
    x = np.arange(len(categories))
    for i, (name, values) in enumerate(series.items()):
        ax.bar(x + i * width, [values.get(c, np.nan) for c in categories], width, label=name)
    ax.set_xticks(x + width * (len(series) - 1) / 2, categories, rotation=30, ha="right",
                  fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    return fig


def line_figure(x: list, series: dict[str, list[float]], xlabel: str, title: str,
                log_x: bool = False):
    """One panel per series against x (matplotlib Figure)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(3.2 * len(series), 3.2), constrained_layout=True)
    for i, (name, ys) in enumerate(series.items()):
        ax = fig.add_subplot(1, len(series), i + 1)
        ax.plot(x, ys, marker="o")
        if log_x:
            ax.set_xscale("log", base=2)
        ax.set_xlabel(xlabel)
        ax.set_title(name, fontsize=9)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    return fig
