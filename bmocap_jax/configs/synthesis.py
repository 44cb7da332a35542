"""What the synthesis settings allow (`bmocap synth --set synthesis.KEY=...`, `--set KEY=...`).

Their dataclasses live beside the code that uses them (synthesis.pipeline.SynthesisParams,
stages.synth.SynthConfig), above this layer, so the rules are registered by class name;
synthesis.evolution.EvolutionParams checks itself on construction.
"""

from __future__ import annotations

from bmocap_jax.configs.base import (
    NON_EMPTY,
    NON_NEGATIVE,
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    Relation,
    at_least,
    one_of,
    register_constraints,
)

SYNTHESIS_PARAMS = "bmocap_jax.synthesis.pipeline.SynthesisParams"
SYNTH_CONFIG = "bmocap_jax.stages.synth.SynthConfig"
FEATURE_MODES = ("reference", "corrected")  # features.humanml3d.MODES (a test keeps them equal)
HEIGHTS = ("ground", "trajectory", "fixed")  # synthesis.pipeline.HEIGHTS (a test keeps them equal)

register_constraints(
    SYNTHESIS_PARAMS,
    Relation(
        ("min_source_poses", "max_source_poses"),
        lambda a, b: a <= b,
        "{min_source_poses} <= {max_source_poses}",
    ),
    multiplier=POSITIVE,
    frames=at_least(2),  # a SLERP needs its start and end pose
    expected_growth=POSITIVE,
    min_source_poses=POSITIVE_INT,
    max_source_poses=POSITIVE_INT,
    mode=one_of(*FEATURE_MODES),
    height=one_of(*HEIGHTS),
    group_clips=POSITIVE_INT,
    max_stance_speed=NON_NEGATIVE,
)
register_constraints(SYNTH_CONFIG, split=NON_EMPTY, shard_clips=POSITIVE_INT, seed=NON_NEGATIVE_INT)
