"""Tokenizer in distribution (the paper's Tab. 2a): FID, R-precision Top-1, MM-Dist and
Diversity of the reconstructed HumanML3D test motions, T2M-GPT's tokenizer against ours
(K = 2048, real : synthetic 1:2).

    bmocap experiment run experiments/tokenizer_in_distribution.py --scale cpu --workdir runs/exp
    bmocap experiment run experiments/tokenizer_in_distribution.py --scale paper \
        --data HumanML3D --synthetic SYNTH --evaluator t2mgpt/evaluator --t2mgpt-vq t2mgpt \
        --workdir runs/exp_paper
"""

NAME = "tokenizer_in_distribution"
ORDER = 2
TITLE = "Tokenizer reconstruction in distribution (test split)"
PAPER = "Tab. 2a (tab:tok-id)"
BASELINE = "T2M-GPT"
NOTE = """T2M-GPT's tokenizer: its released VQ-VAE at `paper` scale; at `cpu` scale the same
recipe (K = 512) trained here on real data only. Ours: K = 2048 at 1:2 (at `cpu` scale
K = 1024: its batch holds 512 latents). Metrics on T2M-GPT's evaluation crops, each
reconstructed on its own, mean of the repeats with the 95% interval; MPJPE (mm) on whole
clips."""
METRICS = {"fid": "FID ↓", "r_precision_top1": "Top-1 ↑", "mm_dist": "MM-Dist ↓",
           "diversity": "Diversity", "mpjpe_mm": "MPJPE (mm) ↓", "utilization": "code use"}
TARGETS = {
    "T2M-GPT": {"fid": 0.132, "r_precision_top1": 0.499, "mm_dist": 3.011, "diversity": 9.764},
    "Ours": {"fid": 0.076, "r_precision_top1": 0.504, "mm_dist": 2.975, "diversity": 9.804},
    "real motion": {},
}


def members(plan):
    return {"T2M-GPT": plan.tokenizer_eval(plan.baseline_tokenizer()),
            "Ours": plan.tokenizer_eval(plan.ours_tokenizer())}


def rows(results):
    out = {}
    for name, r in results.items():
        out[name] = {k: r["fid"][k] for k in ("fid", "r_precision_top1", "mm_dist", "diversity")}
        out[name]["mpjpe_mm"] = r["test"]["mpjpe_mm"]
        out[name]["utilization"] = r["test"]["utilization"]
    real = next(iter(results.values()))["real"]
    out["real motion"] = {k: real[k] for k in ("r_precision_top1", "mm_dist", "diversity")}
    return out
