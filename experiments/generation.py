"""Text-to-motion generation on HumanML3D (the paper's Tab. humanml3d, T2M-GPT rows): T2M-GPT
against T2M-GPT fine-tuned on our tokenizer's tokens, the full metric row (FID, R-precision
Top-1/2/3, MM-Dist, Diversity, MultiModality) with 95% intervals.

    bmocap experiment run experiments/generation.py --scale cpu --workdir runs/exp
    bmocap experiment run experiments/generation.py --scale paper --data HumanML3D \
        --synthetic SYNTH --evaluator t2mgpt/evaluator --t2mgpt-vq t2mgpt \
        --t2mgpt-transformer t2mgpt --clip ViT-B-32.pt --workdir runs/exp_paper
"""

NAME = "generation"
ORDER = 6
TITLE = "Text-to-motion generation: T2M-GPT vs T2M-GPT fine-tuned on our tokens"
PAPER = "Tab. humanml3d (T2M-GPT and T2M-GPT (Ours))"
BASELINE = "T2M-GPT"
NOTE = """The paper's recipe: re-tokenize the training motions with our tokenizer and continue
training T2M-GPT's pretrained transformer on those tokens (same texts, no synthetic motion).
At `paper` scale T2M-GPT is its released transformer with its VQ-VAE, fine-tuned for 300k steps;
at `cpu` scale 'T2M-GPT' is a small generator trained here on the baseline tokenizer's tokens
(hashed text features), and ours is it fine-tuned on our tokens. Categorical sampling, new
samples every repeat; MultiModality only where the scale draws it (`paper`: 10 per item).
'T2M-GPT (continued)' is the control the paper does not give: the same generator trained as many
more steps on its own tokens, so that ours is compared with as much training."""
METRICS = {"fid": "FID ↓", "r_precision_top1": "Top-1 ↑", "r_precision_top2": "Top-2 ↑",
           "r_precision_top3": "Top-3 ↑", "mm_dist": "MM-Dist ↓", "diversity": "Diversity →",
           "multimodality": "MModality ↑"}
_KEYS = tuple(METRICS)
TARGETS = {
    "T2M-GPT": {k: {"mean": m, "ci95": c} for k, (m, c) in zip(_KEYS, (
        (0.116, 0.004), (0.491, 0.003), (0.680, 0.003), (0.775, 0.002), (3.118, 0.011),
        (9.761, 0.081), (1.856, 0.011)))},
    "T2M-GPT (Ours)": {k: {"mean": m, "ci95": c} for k, (m, c) in zip(_KEYS, (
        (0.097, 0.005), (0.464, 0.003), (0.647, 0.002), (0.747, 0.002), (3.271, 0.009),
        (9.594, 0.081), (2.266, 0.095)))},
    "real motion": {},
}


def members(plan):
    return {"T2M-GPT": plan.generator_eval(plan.baseline_generator()),
            "T2M-GPT (continued)": plan.generator_eval(plan.continued_generator()),
            "T2M-GPT (Ours)": plan.generator_eval(plan.ours_generator())}


def rows(results):
    out = {name: {k: r["pred"][k] for k in _KEYS if k in r["pred"]}
           for name, r in results.items()}
    real = next(iter(results.values()))["gt"]
    out["real motion"] = {k: real[k] for k in _KEYS if k in real}
    return out
