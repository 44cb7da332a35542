"""Every notebook in notebooks/ executes headless without error (so none can rot). Those that
read an experiments workdir run in tests/stages/test_experiment.py, on the tiny-scale workdir
it builds (one pytest worker builds and reads it)."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def reads_experiments(path: Path) -> bool:
    return "BMOCAP_EXPERIMENTS" in path.read_text()


def execute(path: Path) -> None:
    """Run the notebook in a fresh kernel (from notebooks/); fail on any cell's error."""
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}
    )
    client.execute()
    errors = [
        o
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
        if o.get("output_type") == "error"
    ]
    assert not errors


ALONE = [p for p in NOTEBOOKS if not reads_experiments(p)]


@pytest.mark.parametrize("path", ALONE, ids=[p.name for p in ALONE])
def test_notebook_runs(path, shared_data):
    execute(path)


def test_every_notebook_is_committed_executed():
    """Committed with its outputs: every code cell ran (in order) and some show results."""
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        code = [c for c in nb.cells if c.cell_type == "code"]
        counts = [c.get("execution_count") for c in code]
        assert code and counts == list(range(1, len(code) + 1)), f"{path.name}: not executed"
        assert sum(bool(c.get("outputs")) for c in code) >= len(code) // 2, path.name
