"""A tiny captioned dataset (HumanML3D layout) and the tiny evaluator config the evaluator tests
(tests/evaluation, tests/stages/test_evaluator.py) train on it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bmocap_jax.configs.evaluator import EvaluatorModelConfig, EvaluatorTrainConfig
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data.humanml3d import Caption

FAMILIES = {
    "walk": ("a person walks forward", "a/DET person/NOUN walk/VERB forward/ADV"),
    "jump": ("someone jumps up", "someone/PRON jump/VERB up/ADV"),
    "wave": ("a man waves his hand", "a/DET man/NOUN wave/VERB his/DET hand/NOUN"),
    "kick": (
        "a person kicks with the left leg",
        "a/DET person/NOUN kick/VERB with/ADP the/DET left/ADJ leg/NOUN",
    ),
    "sit": ("a woman sits down", "a/DET woman/NOUN sit/VERB down/ADV"),
    "turn": ("someone turns around", "someone/PRON turn/VERB around/ADV"),
}

TINY_CONFIG = EvaluatorTrainConfig(
    model=EvaluatorModelConfig(
        dim_word=16,
        dim_movement_enc_hidden=32,
        dim_movement_latent=32,
        dim_text_hidden=32,
        dim_motion_hidden=32,
        dim_coemb_hidden=32,
    ),
    text="vocab",
    batch_size=32,
    movement_steps=30,
    movement_batch_size=16,
    steps=220,
    lr=3e-3,
    movement_lr=3e-3,
    log_every=20,
    eval_every=110,
    save_every=110,
    eval_batches=1,
)


def family_features(rng: np.random.Generator, k: int, n: int) -> np.ndarray:
    """A clip of family k: a family-specific oscillation on a family-specific set of dims, plus
    noise."""
    t = np.arange(n)[:, None] / 20.0
    dims = np.random.default_rng(100 + k).choice(263, 40, replace=False)
    x = rng.normal(scale=0.3, size=(n, 263))
    freq = 0.5 + 0.6 * k
    x[:, dims] += 2.0 * np.sin(2 * np.pi * freq * t + rng.uniform(0, 2 * np.pi))
    return x.astype(np.float32)


def write_dataset(root: Path, per_family: dict[str, int], seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    splits: dict[str, list[str]] = {s: [] for s in per_family}
    index = 0
    for split, count in per_family.items():
        for _ in range(count):
            for k, (text, tokens) in enumerate(FAMILIES.values()):
                cid = f"{index:06d}"
                index += 1
                n = int(rng.integers(44, 190))
                caps = [
                    Caption(text, tuple(tokens.split())),
                    Caption(text.replace("a person", "someone"), tuple(tokens.split())),
                ]
                layout.write_clip(root, cid, features=family_features(rng, k, n), captions=caps)
                splits[split].append(cid)
    for split, ids in splits.items():
        layout.write_split(root, split, ids)
    return root
