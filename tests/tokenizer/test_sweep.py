"""Sweeps: one experiment file, seeded members in hashed workdirs, one results table."""

import json

from bmocap_jax.cli.main import main
from bmocap_jax.stages import sweep

EXPERIMENT = """
from bmocap_jax.configs import tokenizer as tc

def get_config():
    return tc.apply_overrides(tc.CPU_SMALL, ["model.width=16", "model.code_dim=8", "model.depth=1",
        "data.batch_size=4", "run.steps=3", "run.log_every=1", "run.checkpoint_every=3", "data.ratio=1:0"])

def sweep():
    return [{"model.num_codes": 16}, {"model.num_codes": 32}]
"""  # noqa: E501 -- experiment file text written verbatim; keep the string unchanged


def test_sweep_runs_members_and_reproduces(toy_root, tmp_path, capsys):
    exp = tmp_path / "exp.py"
    exp.write_text(EXPERIMENT)
    work = tmp_path / "sweep"
    assert (
        main(
            [
                "sweep",
                str(exp),
                "--data",
                str(toy_root),
                "--workdir",
                str(work),
                "--eval-split",
                "test",
                "--eval-split",
                "ood",
            ]
        )
        == 0
    )
    rows = json.loads((work / "results.json").read_text())
    assert [r["model.num_codes"] for r in rows] == [16, 32]
    assert all(r["mpjpe_global_mm[test]"] > 0 and r["mpjpe_global_mm[ood]"] > 0 for r in rows)
    for r in rows:  # the table's numbers are the member's own evaluation files
        ev = json.loads((work / r["member"] / "eval_ood.json").read_text())
        assert r["mpjpe_global_mm[ood]"] == ev["mpjpe_mm"] == ev["mpjpe_global_mm"]
        log = [json.loads(line) for line in (work / r["member"] / "log.jsonl").open()]
        assert r["active_codes[train]"] == log[-1]["active_codes"]
    assert (work / "results.md").read_text().count("\n") == 4
    assert (work / "codebook_use.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    names = {sweep.member_name({"model.num_codes": 16}), sweep.member_name({"model.num_codes": 32})}
    assert {p.name for p in work.iterdir() if p.is_dir()} == names
    member = json.loads(
        (work / sweep.member_name({"model.num_codes": 16}) / "member.json").read_text()
    )
    assert member["seed"] == 123 and member["overrides"] == {"model.num_codes": 16}
    # running again reproduces the same numbers (finished members are restored, not retrained)
    again = sweep.run_sweep(exp, work, toy_root, None, eval_splits=["test", "ood"], progress=False)
    assert [r["mpjpe_global_mm[test]"] for r in again] == [
        r["mpjpe_global_mm[test]"] for r in rows
    ]
