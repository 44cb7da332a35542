"""Synthetic data evaluation (the paper's Sec. "Synthetic Data Evaluation", Tab. bone_stats,
Fig. 3): prior retention, growth per generation, and per-bone coverage of the synthetic set
against the real one (JS divergence, L1 TV, expansion for the 21 bones) with theta-phi density
figures.

    bmocap experiment run experiments/synthetic_data.py --scale cpu --workdir runs/exp
    bmocap experiment run experiments/synthetic_data.py --scale paper --data HumanML3D \
        --workdir runs/exp_paper [--synthetic SYNTH]     # SYNTH: a finished 'bmocap synth' set
    bmocap experiment report runs/exp
"""

import shutil

NAME = "synthetic_data"
ORDER = 1
TITLE = "Synthetic data: prior retention and per-bone coverage against the real data"
PAPER = "Sec. 4.1 and App. Tab. bone_stats (per-bone JS, TV, expansion), Fig. 3"
BASELINE = None
NOTE = """Retention: the share of evolved children the Akhter & Black prior keeps. JS (natural
log) and TV are distribution shifts, expansion the share of newly reached 3-degree bins over the
real data's support. The paper's per-bone numbers compare 64x synthetic HumanML3D with HumanML3D;
at `cpu` scale it is 2x the embedded dataset's train split."""
BONES = (
    "pelvis->left_hip", "left_hip->left_knee", "left_knee->left_ankle", "left_ankle->left_foot",
    "pelvis->right_hip", "right_hip->right_knee", "right_knee->right_ankle",
    "right_ankle->right_foot", "pelvis->spine1", "spine1->spine2", "spine2->spine3",
    "spine3->neck", "neck->head", "spine3->left_collar", "left_collar->left_shoulder",
    "left_shoulder->left_elbow", "left_elbow->left_wrist", "spine3->right_collar",
    "right_collar->right_shoulder", "right_shoulder->right_elbow", "right_elbow->right_wrist",
)
_PAPER_BONES = (  # JS, TV, expansion (%), Tab. bone_stats, in BONES order
    (1.03, 11.18, 12.94), (2.88, 17.48, 10.92), (5.82, 27.00, 13.30), (8.10, 30.81, 7.71),
    (1.13, 11.79, 13.46), (2.68, 17.27, 10.12), (5.55, 26.10, 12.95), (7.86, 30.48, 6.06),
    (1.24, 12.11, 15.05), (3.34, 22.32, 3.87), (2.35, 17.83, 3.09), (1.75, 16.20, 7.30),
    (2.32, 18.04, 1.31), (1.58, 14.46, 8.54), (1.75, 12.14, 1.24), (2.55, 19.25, 1.91),
    (3.81, 22.44, 0.14), (1.53, 13.90, 8.36), (1.45, 11.31, 0.67), (1.77, 14.99, 1.98),
    (3.28, 21.20, 0.31),
)
METRICS = {"retention": "prior retention", "js": "JS divergence", "tv": "L1 TV",
           "expansion": "expansion", "multiplier": "synthetic / source frames"}
TARGETS = {
    "synthesis": {"retention": 0.6733},
    "mean": {"js": 0.0304, "tv": 0.1849, "expansion": 0.0672},
    **{b: {"js": js / 100, "tv": tv / 100, "expansion": e / 100}
       for b, (js, tv, e) in zip(BONES, _PAPER_BONES)},
}


def members(plan):
    return {"synthesis": plan.synthetic(), "coverage": plan.coverage()}


def rows(results):
    syn, cov = results["synthesis"], results["coverage"]
    out = {"synthesis": {"retention": syn.get("retention"),
                         "multiplier": syn.get("multiplier_achieved")},
           "mean": dict(cov["mean"])}
    for g, n in enumerate(syn.get("growth_per_generation", [])):
        out["synthesis"][f"growth_g{g + 1}"] = n
    out.update({bone: dict(v) for bone, v in cov["bones"].items()})
    return out


def figures(results, out, folders):
    """The coverage job's density figures (Fig. 3 style), copied beside the report."""
    paths = []
    for name in results["coverage"]["figures"]:
        shutil.copyfile(folders["coverage"] / name, out / name)
        paths.append(out / name)
    return paths
