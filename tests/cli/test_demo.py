"""`bmocap demo --quick` runs the whole pipeline and writes its tables and figures."""

import json

from PIL import Image

from bmocap_jax.cli.main import main


def test_quick_demo_writes_summary_tables_and_figures(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "## Tokenizers: real only vs real + synthetic" in printed
    summary = json.loads((out / "summary.json").read_text())
    results = summary["results"]
    for stage in (
        "dataset",
        "codec",
        "prior",
        "trajectory",
        "synthesis",
        "coverage",
        "tokenizer_real_only",
        "tokenizer_real_plus_synthetic",
    ):
        assert stage in results, stage
    assert results["codec"]["real_012314"]["decode_error_m"] < 1e-5
    assert results["synthesis"]["motions"] > 0 and 0 < results["synthesis"]["retention"] <= 1
    assert results["coverage"]["bones"] == 21
    for name in ("tokenizer_real_only", "tokenizer_real_plus_synthetic"):
        assert (
            results[name]["test"]["mpjpe_mm"] > 0 and 0 < results[name]["test"]["utilization"] <= 1
        )
    for gif in ("figures/clips.gif", "figures/synthetic.gif"):
        assert Image.open(out / gif).n_frames > 10
    assert (out / "coverage" / "coverage.md").read_text().count("|") > 100
    assert "| tokenizer |" in (out / "summary.md").read_text()
