"""Tokenizer out of distribution (the paper's Tab. 2b and App. Tab. tok-ood-full): per-frame
MPJPE (mm) on Motion-X++, never seen in training, per paper group (Daily = idea400, Sports =
haa500, Dance = music) and per subset; T2M-GPT's tokenizer, ratio 1:1 and ours (1:2).

    bmocap experiment run experiments/tokenizer_out_of_distribution.py --scale cpu \
        --workdir runs/exp
    bmocap experiment run experiments/tokenizer_out_of_distribution.py --scale paper \
        --data HumanML3D --synthetic SYNTH --evaluator t2mgpt/evaluator --t2mgpt-vq t2mgpt \
        --motionx MOTIONX_HUMANML3D --workdir runs/exp_paper
"""

NAME = "tokenizer_out_of_distribution"
ORDER = 3
TITLE = "Tokenizer reconstruction out of distribution (MPJPE, mm)"
PAPER = "Tab. 2b (tab:tok-ood) and App. Tab. tok-ood-full"
NOTE = """With --motionx the rows are Motion-X++ (resampled to 20 fps): Overall, the paper's
three groups and its seven subsets. At `cpu` scale the out-of-distribution set is the embedded
dataset's held-out families (never in training), one row per family; only Overall has a paper
number to set beside it."""
SUBSETS = ("animation", "haa500", "humman", "idea400", "kungfu", "music", "perform")
_PAPER = {  # Tab. 2b (Overall and groups), App. tok-ood-full (subsets): T2M-GPT, 1:1, ours
    "T2M-GPT": (272.73, 244.70, 322.65, 180.77, (352.7, 322.7, 372.7, 244.7, 438.4, 180.8, 262.3)),
    "ratio 1:1": (278.7, None, None, None, (337.7, 315.3, 382.3, 255.4, 443.2, 196.9, 280.5)),
    "Ours": (252.37, 231.98, 282.74, 161.80, (344.1, 282.7, 358.3, 232.0, 419.0, 161.8, 269.7)),
}
METRICS = {"mpjpe_mm": "MPJPE (mm) ↓"}
TARGETS = {}
for _member, (_overall, _daily, _sports, _dance, _subsets) in _PAPER.items():
    for _row, _v in (("Overall", _overall), ("Daily", _daily), ("Sports", _sports),
                     ("Dance", _dance), *zip(SUBSETS, _subsets)):
        if _v is not None:
            TARGETS[f"{_member} / {_row}"] = {"mpjpe_mm": _v}


def baseline_of(row):
    """Each member's row is compared with T2M-GPT's row of the same group or subset."""
    return "T2M-GPT / " + row.split(" / ", 1)[1]


def members(plan):
    return {"T2M-GPT": plan.tokenizer_eval(plan.baseline_tokenizer()),
            "ratio 1:1": plan.tokenizer_eval(plan.ours_tokenizer("1:1")),
            "Ours": plan.tokenizer_eval(plan.ours_tokenizer())}


def rows(results):
    out = {}
    for name, r in results.items():
        ood = r["ood"]
        out[f"{name} / Overall"] = {"mpjpe_mm": ood["overall"]}
        for group, v in ood["groups"].items():
            out[f"{name} / {group}"] = {"mpjpe_mm": v}
        for subset, v in ood["subsets"].items():
            out[f"{name} / {subset}"] = {"mpjpe_mm": v}
    return out


def figures(results, out, folders):
    from bmocap_jax.stages.experiment_report import bar_figure, save_figure

    series = {name: {"Overall": r["ood"]["overall"], **r["ood"]["groups"], **r["ood"]["subsets"]}
              for name, r in results.items()}
    fig = bar_figure(series, "MPJPE (mm)", "Out-of-distribution reconstruction")
    return [save_figure(fig, out / "ood_mpjpe.png")]
