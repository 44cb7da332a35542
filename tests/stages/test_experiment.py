"""The paper's experiments as cached jobs: plans, hashes, the tiny-scale run of every file,
its report against the paper's numbers, reuse, resume and determinism."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import pytest

from bmocap_jax import fileio
from bmocap_jax.configs.experiment import PAPER, TINY
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.stages import experiment as ex
from bmocap_jax.stages import experiment_report as rep
from tests import test_notebooks

REPO = Path(__file__).resolve().parents[2]
FILES = sorted((REPO / "experiments").glob("*.py"))
PAPER_TABLES = {"synthetic_data", "tokenizer_in_distribution", "tokenizer_out_of_distribution",
                "codebook_size", "mixing_ratio", "generation", "continuation"}


def _jobs(job: ex.Job) -> list[ex.Job]:
    out = [job]
    for _, dep in job.inputs:
        out += _jobs(dep)
    return out


def test_one_file_per_paper_table():
    modules = [ex.load_experiment(p) for p in FILES]
    assert {m.NAME for m in modules} == PAPER_TABLES
    assert sorted(m.ORDER for m in modules) == list(range(1, 8))


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_every_file_plans_at_every_scale(path):
    module = ex.load_experiment(path)
    full = ex.Inputs(data=Path("HML"), synthetic=Path("SYN"), evaluator=Path("EVAL"),
                     motionx=Path("MX"), t2mgpt_vq=Path("vq.pth"),
                     t2mgpt_transformer=Path("trans.pth"), clip=Path("clip.pt"))
    for scale, inputs in ((TINY, ex.Inputs()), (PAPER, full)):
        members = module.members(ex.Plan(scale, inputs))
        assert members and len({j.name for j in members.values()}) == len(members)
        for job in members.values():
            for dep in _jobs(job):
                assert dep.kind in ex.KINDS
    # at paper scale T2M-GPT is the released checkpoint, never a job trained here
    plan = ex.Plan(PAPER, full)
    assert plan.baseline_tokenizer().params == {"pretrained": str(Path("vq.pth").resolve())}


def test_paper_scale_names_what_it_lacks():
    modules = [ex.load_experiment(p) for p in FILES]
    with pytest.raises(ConfigError) as err:
        ex.check_inputs(modules, PAPER, ex.Inputs(data=Path("HML")))
    for flag in ("--evaluator", "--t2mgpt-vq", "--t2mgpt-transformer", "--clip", "--motionx"):
        assert flag in str(err.value)
    assert "--data" not in str(err.value) and "--synthetic" not in str(err.value)
    # the synthetic-data table reads only the real data
    synthetic = [m for m in modules if m.NAME == "synthetic_data"]
    ex.check_inputs(synthetic, PAPER, ex.Inputs(data=Path("HML")))
    with pytest.raises(ConfigError, match="--data") as err:
        ex.check_inputs(synthetic, PAPER, ex.Inputs())
    assert "--evaluator" not in str(err.value)
    ex.check_inputs(modules, TINY, ex.Inputs())  # the embedded data needs nothing
    plan = ex.Plan(PAPER, ex.Inputs())
    with pytest.raises(ConfigError, match="--data"):
        plan.dataset()
    plan = ex.Plan(PAPER, ex.Inputs(data=Path("HML")))
    with pytest.raises(ConfigError, match="--evaluator"):
        plan.evaluator()
    with pytest.raises(ConfigError, match="--t2mgpt-vq"):
        plan.baseline_tokenizer()
    plan = ex.Plan(PAPER, ex.Inputs(data=Path("HML"), t2mgpt_vq=Path("vq")))
    with pytest.raises(ConfigError, match="--t2mgpt-transformer"):
        plan.baseline_generator()


def test_job_names_hash_config_seed_and_inputs():
    plan = ex.Plan(TINY)
    assert plan.tokenizer(32, "1:2").name == ex.Plan(TINY).tokenizer(32, "1:2").name
    other_seed = ex.Plan(dataclasses.replace(TINY, seed=1))
    names = {plan.tokenizer(32, "1:2").name, plan.tokenizer(64, "1:2").name,
             plan.tokenizer(32, "1:1").name, other_seed.tokenizer(32, "1:2").name}
    assert len(names) == 4
    # a change upstream (the dataset's size) renames every job that reads it
    bigger = ex.Plan(dataclasses.replace(TINY, toy_clips=TINY.toy_clips + 1))
    assert bigger.tokenizer(32, "1:0").name != plan.tokenizer(32, "1:0").name
    assert bigger.tokenizer(32, "1:0").params == plan.tokenizer(32, "1:0").params
    # the resolved config is in the job, not the preset name
    config = plan.tokenizer(32, "1:2").params["config"]
    assert config["model"]["num_codes"] == 32 and config["data"]["ratio"] == "1:2"
    # a real-only tokenizer does not read the synthetic set
    assert plan.tokenizer(32, "1:0").input("synthetic") is None


def test_bad_files_and_scales_are_refused(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("NAME = 'x'\n")
    with pytest.raises(ConfigError, match="missing ORDER"):
        ex.load_experiment(bad)
    with pytest.raises(ConfigError, match="not found"):
        ex.load_experiment(tmp_path / "nope.py")
    with pytest.raises(ConfigError, match="--scale"):
        ex.scale_config("huge")
    with pytest.raises(DataError, match="no experiment has run"):
        rep.write_report(tmp_path)


def _report(workdir: Path, name: str) -> dict:
    return fileio.read_json(workdir / name / "report.json")


def test_every_experiment_reports_beside_the_paper(tiny_experiments):
    text = (tiny_experiments / "report.md").read_text()
    for module in (ex.load_experiment(p) for p in FILES):
        data = _report(tiny_experiments, module.NAME)
        assert module.TITLE in text and data["scale"] == "tiny"
        assert [m for m, _ in data["members"]] == list(module.members(ex.Plan(TINY)))
        # every paper number of a row we produce sits in the paper column, unchanged
        for record in data["table"]:
            target = module.TARGETS.get(record["row"], {}).get(record["metric"])
            want = target["mean"] if isinstance(target, dict) else target
            assert record["paper"] == want
            if record["ours"] is not None and want is not None:
                assert record["ours_minus_paper"] == pytest.approx(record["ours"] - want)
        for figure in data["figures"]:
            assert (tiny_experiments / module.NAME / figure).read_bytes()[:4] == b"\x89PNG"


def test_changes_against_the_baseline_are_recomputable(tiny_experiments):
    data = _report(tiny_experiments, "tokenizer_in_distribution")
    rows = data["rows"]
    ours = next(r for r in data["table"] if r["row"] == "Ours" and r["metric"] == "fid")
    base = rows["T2M-GPT"]["fid"]["mean"]
    assert ours["ours_vs_baseline"] == pytest.approx((rows["Ours"]["fid"]["mean"] - base) / base)
    assert ours["paper_vs_baseline"] == pytest.approx((0.076 - 0.132) / 0.132)
    real = [r for r in data["table"] if r["row"] == "real motion"]
    assert real and all(r["ours_vs_baseline"] is None for r in real)


def test_tables_carry_the_pipeline_numbers(tiny_experiments):
    syn = _report(tiny_experiments, "synthetic_data")["rows"]
    assert 0 < syn["synthesis"]["retention"] <= 1
    assert len([r for r in syn if "->" in r]) == 21
    assert all(0 <= v["js"] <= 0.6932 and 0 <= v["tv"] <= 1 for r, v in syn.items() if "->" in r)
    ood = _report(tiny_experiments, "tokenizer_out_of_distribution")["rows"]
    # the embedded dataset's held-out families are the out-of-distribution rows
    assert {"T2M-GPT / kick", "T2M-GPT / arm_circles", "Ours / Overall"} <= set(ood)
    gen = _report(tiny_experiments, "generation")["rows"]
    for row in ("T2M-GPT", "T2M-GPT (Ours)"):
        assert gen[row]["fid"]["mean"] >= 0 and gen[row]["fid"]["ci95"] >= 0
        assert 0 <= gen[row]["r_precision_top1"]["mean"] <= gen[row]["r_precision_top3"]["mean"]
    # the fine-tuned generator starts from the baseline generator's job
    ours = ex.Plan(TINY).ours_generator()
    result = fileio.read_json(tiny_experiments / "jobs" / ours.name / "result.json")
    assert result["init"] == ex.Plan(TINY).baseline_generator().name
    assert result["num_codes"] == TINY.ours_codes


def test_a_second_run_reuses_every_job_and_gives_the_same_report(tiny_experiments, tmp_path):
    before = (tiny_experiments / "report.md").read_bytes()
    path = REPO / "experiments" / "codebook_size.py"
    runner_seconds = ex.run_experiment(path, tiny_experiments, TINY, progress=False)
    assert runner_seconds  # results came back
    times = fileio.read_json(tiny_experiments / "codebook_size" / "seconds.json")
    rep.write_report(tiny_experiments)
    assert (tiny_experiments / "report.md").read_bytes() == before
    assert fileio.read_json(tiny_experiments / "codebook_size" / "seconds.json") == times


def test_an_interrupted_job_runs_again_in_its_folder(tiny_experiments, tmp_path):
    """A job folder without result.json (an interrupted run) runs again; its trainer resumes
    from the checkpoint it left, and the result is the same."""
    work = tmp_path / "work"
    job = ex.Plan(TINY).tokenizer_eval(ex.Plan(TINY).baseline_tokenizer())
    for dep in _jobs(job):
        if dep.kind != "evaluator":
            continue
        shutil.copytree(tiny_experiments / "jobs" / dep.name, work / "jobs" / dep.name)
    tok = ex.Plan(TINY).baseline_tokenizer()
    data = ex.Plan(TINY).dataset()
    for dep in (tok, data):
        shutil.copytree(tiny_experiments / "jobs" / dep.name, work / "jobs" / dep.name)
    (work / "jobs" / tok.name / "result.json").unlink()
    runner = ex.Runner(work, progress=False)
    result = runner.result(job)
    assert set(runner.seconds) == {tok.name, job.name}  # only the unfinished ones ran
    want = fileio.read_json(tiny_experiments / "jobs" / job.name / "result.json")
    assert json.dumps(result, sort_keys=True) == json.dumps(want, sort_keys=True)


def test_same_seed_same_tables_bit_for_bit(tiny_experiments, tmp_path):
    """Two experiments run again in a new workdir give the same report bytes. The dataset,
    synthetic set and evaluator jobs are copied over (their own determinism is tested in
    tests/data/test_toy.py, tests/synthesis/test_determinism.py and tests/stages/
    test_evaluator.py); the coverage, the tokenizers and every evaluation run again."""
    work = tmp_path / "again"
    plan = ex.Plan(TINY)
    for job in (plan.dataset(), plan.trajectory(), plan.synthetic(), plan.evaluator()):
        shutil.copytree(tiny_experiments / "jobs" / job.name, work / "jobs" / job.name)
    for name in ("synthetic_data", "tokenizer_in_distribution"):
        ex.run_experiment(REPO / "experiments" / f"{name}.py", work, TINY, progress=False)
    rep.write_report(work)
    for name in ("synthetic_data", "tokenizer_in_distribution"):
        assert (work / name / "report.json").read_bytes() == \
            (tiny_experiments / name / "report.json").read_bytes()
        assert (work / name / "report.md").read_bytes() == \
            (tiny_experiments / name / "report.md").read_bytes()


def test_cli_report(tiny_experiments, capsys):
    from bmocap_jax.cli.main import main

    assert main(["experiment", "report", str(tiny_experiments)]) == 0
    out = capsys.readouterr().out
    assert "Codebook size ablation" in out and "report:" in out


NOTEBOOKS = [p for p in test_notebooks.NOTEBOOKS if test_notebooks.reads_experiments(p)]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs_on_the_tiny_workdir(path, shared_data, tiny_experiments, monkeypatch):
    monkeypatch.setenv("BMOCAP_EXPERIMENTS", str(tiny_experiments))
    monkeypatch.setenv("BMOCAP_EXPERIMENTS_SCALE", "tiny")
    test_notebooks.execute(path)


@pytest.mark.skipif(not os.environ.get("BMOCAP_LONG_TESTS"),
                    reason="about 30 minutes on 2 CPU cores: set BMOCAP_LONG_TESTS=1 to run")
def test_cpu_scale_tables_are_the_same_bits_twice(tmp_path):
    """At `cpu` scale, synthetic_data and tokenizer_in_distribution run twice from nothing (every
    job, the embedded dataset included) give the same report bytes."""
    from bmocap_jax.configs.experiment import CPU

    names = ("synthetic_data", "tokenizer_in_distribution")
    for run in ("a", "b"):
        for name in names:
            ex.run_experiment(REPO / "experiments" / f"{name}.py", tmp_path / run, CPU,
                              progress=False)
        rep.write_report(tmp_path / run)
    for name in names:
        for file in ("report.json", "report.md"):
            assert (tmp_path / "a" / name / file).read_bytes() == \
                (tmp_path / "b" / name / file).read_bytes()
