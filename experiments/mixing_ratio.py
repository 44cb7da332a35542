"""Mixing ratio ablation (the paper's App. Tab. hml_ablation, K = 2048): in-distribution FID
and Top-1, out-of-distribution MPJPE (Overall, Daily, Sports, Dance) and code use for real only,
1:1, 1:2 and 1:4, beside T2M-GPT's tokenizer.

    bmocap experiment run experiments/mixing_ratio.py --scale cpu --workdir runs/exp
    bmocap experiment run experiments/mixing_ratio.py --scale paper --data HumanML3D \
        --synthetic SYNTH --evaluator t2mgpt/evaluator --t2mgpt-vq t2mgpt \
        --motionx MOTIONX_HUMANML3D --workdir runs/exp_paper
"""

NAME = "mixing_ratio"
ORDER = 5
TITLE = "Mixing ratio ablation (real : synthetic)"
PAPER = "App. Tab. hml_ablation"
BASELINE = "T2M-GPT"
NOTE = """Ratios are real : synthetic windows per batch at our K (2048; `cpu` scale 1024);
'ratio 1:0' (real only at our K) is not in the paper's table. Out of distribution: Motion-X++
with --motionx, else the embedded dataset's held-out families (Overall only)."""
METRICS = {"fid": "FID ↓", "r_precision_top1": "Top-1 ↑", "ood_overall": "OOD MPJPE Overall ↓",
           "ood_daily": "OOD Daily ↓", "ood_sports": "OOD Sports ↓", "ood_dance": "OOD Dance ↓",
           "utilization": "code use"}
_KEYS = ("fid", "r_precision_top1", "ood_overall", "ood_daily", "ood_sports", "ood_dance",
         "utilization")
TARGETS = {
    "T2M-GPT": dict(zip(_KEYS, (0.132, 0.499, 272.5, 251.2, 314.4, 183.8))),
    "ratio 1:4": dict(zip(_KEYS, (0.081, 0.497, 255.7, 239.1, 269.6, 191.5, 0.785))),
    "ratio 1:2": dict(zip(_KEYS, (0.076, 0.504, 252.4, 232.0, 282.7, 161.8, 0.764))),
    "ratio 1:1": dict(zip(_KEYS, (0.046, 0.504, 278.7, 255.4, 315.3, 196.9, 0.767))),
}


def members(plan):
    out = {"T2M-GPT": plan.tokenizer_eval(plan.baseline_tokenizer())}
    for ratio in plan.scale.ratios:
        out[f"ratio {ratio}"] = plan.tokenizer_eval(plan.ours_tokenizer(ratio))
    return out


def rows(results):
    out = {}
    for name, r in results.items():
        ood = r["ood"]
        out[name] = {"fid": r["fid"]["fid"], "r_precision_top1": r["fid"]["r_precision_top1"],
                     "ood_overall": ood["overall"]}
        for group in ("Daily", "Sports", "Dance"):
            if group in ood["groups"]:
                out[name][f"ood_{group.lower()}"] = ood["groups"][group]
        out[name]["utilization"] = r["test"]["utilization"]
    return out
