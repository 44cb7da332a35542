"""The scales an experiment of `experiments/` runs at (`bmocap experiment run --scale NAME`).

`tiny`: seconds per job, what the tests run. `cpu`: the embedded dataset at `cpu_small` widths,
minutes per job on 2 CPU cores. `paper`: HumanML3D with the paper's presets and steps (one GPU;
the real data, the converted T2M-GPT checkpoints and the evaluator come from the command line).
Each stage's settings are its preset name plus `--set`-style overrides; the resolved configs
name the job folders (stages.experiment).
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class ScaleConfig:
    name: str
    seed: int = 0
    toy_clips: int = 280  # the embedded dataset's size (unused when --data names real data)
    trajectory_preset: str = "cpu_small"
    trajectory: tuple[str, ...] = ()
    synthetic_multiplier: float = 2.0
    synthetic_generations: int = 11
    evaluator_preset: str = "cpu_small"  # '' when the evaluator must be given (--evaluator)
    evaluator: tuple[str, ...] = ()
    tokenizer_preset: str = "cpu_small"
    tokenizer: tuple[str, ...] = ()
    baseline_codes: int = 512  # T2M-GPT's K; its tokenizer is real only
    ours_codes: int = 1024  # our tokenizer's K (the paper: 2048)
    ours_ratio: str = "1:2"  # the paper's final ratio
    codebook_sizes: tuple[int, ...] = (256, 512, 1024, 2048, 4096)
    codebook_ratio: str = "1:1"  # the paper's codebook ablation ratio
    ratios: tuple[str, ...] = ("1:0", "1:1", "1:2", "1:4")
    generator_preset: str = "cpu_small"
    generator: tuple[str, ...] = ()
    finetune_steps: int = 600  # steps of the fine-tune from the baseline generator
    validate_generator: bool = True  # keep the best-FID checkpoint on the val split
    repeats: int = 5  # evaluation repeats (the paper: 20)
    mm_samples: int = 0  # MultiModality samples per item (T2M-GPT: 10; 0 = not measured)
    prefix_frames: int = 40  # continuation prefix
    pretrained: bool = False  # baseline tokenizer and generator from converted T2M-GPT files


TINY = ScaleConfig(  # the quick demo's model sizes: the tests compile their programs once
    name="tiny",
    toy_clips=260,
    trajectory=("run.steps=8", "run.checkpoint_every=8", "model.width=32", "model.depth=1",
                "model.mlp_dim=64", "model.head_hidden=32", "data.batch_size=8"),
    synthetic_multiplier=0.25,
    synthetic_generations=2,
    evaluator=("model.dim_word=16", "model.dim_movement_enc_hidden=32",
               "model.dim_movement_latent=32", "model.dim_text_hidden=32",
               "model.dim_motion_hidden=32", "model.dim_coemb_hidden=32", "movement_steps=10",
               "movement_batch_size=16", "steps=40", "eval_every=40", "save_every=40",
               "log_every=20", "batch_size=32", "eval_batches=1"),
    tokenizer=("run.steps=12", "run.checkpoint_every=12", "run.log_every=6", "model.width=32",
               "model.code_dim=32", "model.depth=1", "data.batch_size=8"),
    baseline_codes=128,
    ours_codes=256,
    codebook_sizes=(128, 256),
    ratios=("1:0", "1:2"),
    generator=("run.steps=8", "run.checkpoint_every=8", "run.log_every=4", "run.eval_every=8",
               "model.embed_dim=32", "model.num_layers=1", "model.n_head=2",
               "data.batch_size=8"),
    finetune_steps=4,
    validate_generator=False,
    repeats=2,
    prefix_frames=16,
)

CPU = ScaleConfig(  # every table in about an hour on 2 CPU cores
    name="cpu",
    trajectory=("run.steps=800", "run.checkpoint_every=800"),
    evaluator=("movement_steps=150", "steps=500"),
    tokenizer=("run.steps=800", "run.checkpoint_every=800", "run.log_every=50"),
    codebook_sizes=(256, 1024, 4096),
    generator=("run.steps=600", "run.checkpoint_every=600", "run.eval_every=200",
               "optim.milestones=[480]"),
    finetune_steps=400,
)

PAPER = ScaleConfig(
    name="paper",
    toy_clips=0,
    trajectory_preset="paper",
    synthetic_multiplier=64.0,
    evaluator_preset="",
    tokenizer_preset="paper",
    baseline_codes=512,
    ours_codes=2048,
    codebook_sizes=(1024, 2048, 4096, 8192, 16384, 32768),
    ratios=("1:0", "1:1", "1:2", "1:4"),
    generator_preset="paper",
    finetune_steps=300_000,  # T2M-GPT's protocol, as the paper follows it
    repeats=20,
    mm_samples=10,
    pretrained=True,
)

SCALES = {s.name: s for s in (TINY, CPU, PAPER)}
