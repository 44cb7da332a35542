"""Codebook size ablation (the paper's App. Tab. nb_code_ablation, real : synthetic 1:1):
reconstruction FID, R-precision, MM-Dist, Diversity, code use, perplexity and MPJPE per K.

    bmocap experiment run experiments/codebook_size.py --scale cpu --workdir runs/exp
    bmocap experiment run experiments/codebook_size.py --scale paper --data HumanML3D \
        --synthetic SYNTH --evaluator t2mgpt/evaluator --workdir runs/exp_paper
"""

NAME = "codebook_size"
ORDER = 4
TITLE = "Codebook size ablation (ratio 1:1)"
PAPER = "App. Tab. nb_code_ablation"
BASELINE = None
NOTE = """K 1024 ... 32768 at `paper` scale, 256, 1024, 4096 at `cpu` scale (whose batch holds 512
latents per step; a code's EMA count settles at its hits per step, so large K starve there
sooner). The paper: K = 2048 keeps about 76% of codes active and is within 0.001 FID of the best
(K = 4096)."""
METRICS = {"fid": "FID ↓", "r_precision_top1": "Top-1 ↑", "r_precision_top3": "Top-3 ↑",
           "mm_dist": "MM-Dist ↓", "diversity": "Diversity", "utilization": "code use",
           "perplexity": "perplexity", "mpjpe_mm": "MPJPE (mm) ↓"}
_PAPER = {  # FID, Top-1, Top-3, matching (MM-Dist), Diversity
    1024: (0.107, 0.490, 0.777, 3.106, 9.666), 2048: (0.094, 0.490, 0.778, 3.105, 9.685),
    4096: (0.093, 0.488, 0.778, 3.098, 9.562), 8192: (0.120, 0.488, 0.778, 3.116, 9.600),
    16384: (0.126, 0.481, 0.773, 3.147, 9.632), 32768: (0.112, 0.458, 0.745, 3.273, 9.467),
}
TARGETS = {f"K={k}": dict(zip(("fid", "r_precision_top1", "r_precision_top3", "mm_dist",
                                "diversity"), v)) for k, v in _PAPER.items()}
TARGETS["K=2048"]["utilization"] = 0.76


def members(plan):
    s = plan.scale
    return {f"K={k}": plan.tokenizer_eval(plan.tokenizer(k, s.codebook_ratio))
            for k in s.codebook_sizes}


def rows(results):
    out = {}
    for name, r in results.items():
        out[name] = {k: r["fid"][k] for k in
                     ("fid", "r_precision_top1", "r_precision_top3", "mm_dist", "diversity")}
        out[name].update({k: r["test"][k] for k in ("utilization", "perplexity", "mpjpe_mm")})
    return out


def figures(results, out, folders):
    from bmocap_jax.stages.experiment_report import line_figure, save_figure

    ks = [r["num_codes"] for r in results.values()]
    table = rows(results)
    series = {
        "reconstruction FID": [v["fid"]["mean"] for v in table.values()],
        "code use (test)": [v["utilization"] for v in table.values()],
        "MPJPE test (mm)": [v["mpjpe_mm"] for v in table.values()],
    }
    fig = line_figure(ks, series, "codebook size K", "Codebook size ablation", log_x=True)
    return [save_figure(fig, out / "codebook_size.png")]
