"""Run in subprocesses: the trajectory, generator and evaluator trainings at tiny sizes, on one
process with 4 fake CPU devices or as one of two processes with 2 each.

Usage: python distributed_stages.py prepare ROOT
       python distributed_stages.py single ROOT          (XLA_FLAGS: 4 host devices)
       python distributed_stages.py I PORT ROOT          (XLA_FLAGS: 2 host devices)
Training runs write ROOT/single or ROOT/multi; each prints one JSON line of last losses.
"""

import dataclasses
import json
import sys
from pathlib import Path

from bmocap_jax.infra import distributed

TRAJECTORY = [
    "model.width=32", "model.depth=1", "model.heads=2", "model.mlp_dim=64", "model.head_hidden=32",
    "data.batch_size=8", "data.min_window=16", "data.max_window=64", "optim.warmup_steps=10",
    "run.log_every=1", "run.checkpoint_every=1000", "run.steps=4",
]
GENERATOR = [
    "model.embed_dim=32", "model.num_layers=1", "model.n_head=2", "data.batch_size=4",
    "run.log_every=1", "run.checkpoint_every=3", "run.steps=4", "optim.milestones=[]",
    "model.num_codes=32",
]
TOKENIZER = [
    "model.width=16", "model.code_dim=8", "model.num_codes=32", "model.depth=1",
    "data.batch_size=8", "data.window=32", "run.steps=2", "data.ratio=1:0",
]


def prepare(root: Path) -> None:
    from bmocap_jax.configs import tokenizer as tc
    from bmocap_jax.data import toy
    from bmocap_jax.generator.text import HashedTextEncoder
    from bmocap_jax.stages import text_features
    from bmocap_jax.stages import tokenizer as tok
    from tests.evaluation.captioned import write_dataset

    toy.write_toy_dataset(root / "toy", clips=24, seed=0, progress=False)
    tok.train(tc.get_config("cpu_small", TOKENIZER), root / "tok", root / "toy", progress=False)
    tok.tokenize_dataset(tok.load_tokenizer(root / "tok"), root / "toy", root / "tokens",
                         progress=False)
    text_features.write_text_features(root / "toy", root / "text", HashedTextEncoder(),
                                      progress=False)
    write_dataset(root / "captioned", {"train": 8, "test": 6})


def train_all(root: Path, work: Path) -> dict:
    from bmocap_jax.configs import generator as gc
    from bmocap_jax.configs import trajectory as trc
    from bmocap_jax.stages import evaluator, generator, trajectory
    from tests.evaluation.captioned import TINY_CONFIG

    traj = trajectory.train(trc.get_config("cpu_small", TRAJECTORY), work / "traj", root / "toy",
                            progress=False)
    gen = generator.train(gc.get_config("cpu_small", GENERATOR), work / "gen", root / "tokens",
                          root / "text", progress=False)
    cfg = dataclasses.replace(TINY_CONFIG, movement_steps=4, steps=4, log_every=1, eval_every=4,
                              save_every=4)
    ev = evaluator.train_evaluator(root / "captioned", work / "eval", cfg, progress=False)
    return {"trajectory": traj["last"]["loss"], "generator": gen["last"]["loss"],
            "evaluator_steps": ev.meta["provenance"]["steps"]}


def main() -> None:
    if sys.argv[1] == "prepare":
        prepare(Path(sys.argv[2]))
        print(json.dumps({"prepared": sys.argv[2]}))
        return
    if sys.argv[1] == "single":
        root, work = Path(sys.argv[2]), Path(sys.argv[2]) / "single"
    else:
        index, port, root = int(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3])
        distributed.initialize(f"127.0.0.1:{port}", num_processes=2, process_id=index)
        work = root / "multi"
    print(json.dumps(train_all(root, work)))


if __name__ == "__main__":
    main()
