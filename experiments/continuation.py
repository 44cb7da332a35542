"""Motion continuation (the paper claims "more coherent and dynamic long-term predictions" and
gives no table): every test clip keeps its first frames and each generator continues it from
their codes under a caption; FID, R-precision, MM-Dist and Diversity of the spliced motions, and
the velocity jump at the seam against the real clips'.

    bmocap experiment run experiments/continuation.py --scale cpu --workdir runs/exp
    bmocap experiment run experiments/continuation.py --scale paper --data HumanML3D \
        --synthetic SYNTH --evaluator t2mgpt/evaluator --t2mgpt-vq t2mgpt \
        --t2mgpt-transformer t2mgpt --clip ViT-B-32.pt --workdir runs/exp_paper
"""

NAME = "continuation"
ORDER = 7
TITLE = "Motion continuation with T2M-GPT's tokens and with ours"
PAPER = "Abstract and Sec. 1 (no numbers given)"
BASELINE = "T2M-GPT"
NOTE = """The generators of experiments/generation.py, with its control ('continued'). The
prefix is 40 frames (`cpu`, `paper`) = 10 tokens; the seam jump is the mean joint-velocity
change (m/s) at the first generated frame (the real motion's row: the same change at that frame
of the real clips)."""
METRICS = {"fid": "FID ↓", "r_precision_top1": "Top-1 ↑", "r_precision_top3": "Top-3 ↑",
           "mm_dist": "MM-Dist ↓", "diversity": "Diversity →",
           "jump_m_s": "seam jump (m/s)"}
TARGETS = {}


def members(plan):
    return {"T2M-GPT": plan.continuation(plan.baseline_generator()),
            "T2M-GPT (continued)": plan.continuation(plan.continued_generator()),
            "T2M-GPT (Ours)": plan.continuation(plan.ours_generator())}


def rows(results):
    out = {}
    for name, r in results.items():
        out[name] = {k: r["pred"][k] for k in ("fid", "r_precision_top1", "r_precision_top3",
                                               "mm_dist", "diversity") if k in r["pred"]}
        out[name]["jump_m_s"] = r["seam"]["generated_jump_m_s"]
    first = next(iter(results.values()))
    out["real motion"] = {k: first["gt"][k] for k in ("r_precision_top1", "r_precision_top3",
                                                      "mm_dist", "diversity")}
    out["real motion"]["jump_m_s"] = first["seam"]["real_jump_m_s"]
    return out
