"""`bmocap demo --quick` runs the whole pipeline and writes its tables and figures."""

import json

from PIL import Image

from bmocap_jax.cli.main import main


def test_quick_demo_on_a_fresh_machine_says_what_it_lacks(tmp_path, capsys, monkeypatch):
    """The quick demo with no shared data (--no-shared, no prior folder in the environment):
    every stage runs, and the start of the run and the summary say which real inputs are
    missing, what that changes, and how to supply them."""
    monkeypatch.delenv("BMOCAP_POSE_PRIOR_DIR", raising=False)
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--no-shared", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    head = printed.split("== dataset")[0]
    assert "HumanML3D samples: missing" in head and "Akhter & Black pose prior: missing" in head
    assert "jointAngleModel_v2.mat" in head and "humanml3d_samples" in head
    assert "WARNING: the Akhter & Black prior was not found" in printed
    md = (out / "summary.md").read_text()
    inputs = md.split("## Inputs")[1].split("##")[0]
    assert "HumanML3D samples: **missing**" in inputs and "NOT the paper's pipeline" in inputs
    assert "(none: the HumanML3D samples are missing, see Inputs)" in md
    assert "## Tokenizers: real only vs real + synthetic" in printed
    summary = json.loads((out / "summary.json").read_text())
    results = summary["results"]
    assert results["inputs"] == {
        "humanml3d_samples": {"found": False, "path": None},
        "pose_prior": {"found": False, "path": None},
    }
    assert results["prior"]["prior"] != "akhter_black_2015"
    assert not any(k.startswith("real") for k in results["codec"])
    for stage in (
        "dataset",
        "codec",
        "prior",
        "trajectory",
        "synthesis",
        "coverage",
        "tokenizer_real_only",
        "tokenizer_real_plus_synthetic",
        "generator_real_only",
        "generator_real_plus_synthetic",
    ):
        assert stage in results, stage
    assert results["synthesis"]["motions"] > 0 and 0 < results["synthesis"]["retention"] <= 1
    assert results["coverage"]["bones"] == 21
    for name in ("tokenizer_real_only", "tokenizer_real_plus_synthetic"):
        assert (
            results[name]["test"]["mpjpe_mm"] > 0 and 0 < results[name]["test"]["utilization"] <= 1
        )
    for name in ("generator_real_only", "generator_real_plus_synthetic"):
        g = results[name]
        assert g["clips_tokenized"] > 0 and g["checkpoint"] == "latest (step 12)"
        assert g["sample"]["frames"] >= 4 and g["continuation"]["prefix_frames"] == 16
        assert g["continuation"]["real_seam_jump_m_s"] >= 0
        assert (out / "generators" / name[10:] / "continued" / "continuation.json").is_file()
    assert "## Generators: fine-tuned on each tokenizer's tokens" in printed
    for gif in ("figures/clips.gif", "figures/synthetic.gif"):
        assert Image.open(out / gif).n_frames > 10
    assert (out / "coverage" / "coverage.md").read_text().count("|") > 100
    assert "| tokenizer |" in (out / "summary.md").read_text()


def test_demo_finds_the_shared_inputs(shared_data, monkeypatch):
    from bmocap_jax.stages import demo

    monkeypatch.delenv("BMOCAP_POSE_PRIOR_DIR", raising=False)
    inputs = demo.find_inputs(shared_data)
    assert inputs["humanml3d_samples"] == {**inputs["humanml3d_samples"], "found": True,
                                           "path": str(shared_data / "humanml3d_samples")}
    assert inputs["pose_prior"]["found"] and inputs["pose_prior"]["source"] == "the shared data"
    lines = demo.describe_inputs(inputs)
    assert all(": found (" in line for line in lines)
    monkeypatch.setenv("BMOCAP_POSE_PRIOR_DIR", str(shared_data / "pose_prior"))
    only_env = demo.find_inputs(None)
    assert not only_env["humanml3d_samples"]["found"]
    assert only_env["pose_prior"]["source"] == "$BMOCAP_POSE_PRIOR_DIR"


def test_demo_refuses_a_wrong_data_folder_before_writing(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--data", str(tmp_path / "nowhere"), "--out", str(out)]) == 2
    assert "nowhere" in capsys.readouterr().err and not out.exists()
