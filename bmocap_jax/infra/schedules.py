"""Learning-rate schedules shared by the training steps (pure, jit-able functions of the step)."""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp


def resolve_milestones(
    milestones: Sequence[int], fractions: Sequence[float], total_steps: int
) -> tuple[int, ...]:
    """Absolute milestones plus round(f x total_steps) for each fraction, sorted, unique."""
    derived = [int(round(f * total_steps)) for f in fractions]
    return tuple(sorted(set(int(m) for m in milestones) | set(derived)))


def warmup_multistep(
    lr: float, warmup_steps: int, milestones: Sequence[int], gamma: float
):
    """Linear warm-up to lr over `warmup_steps` (lr x (s + 1) / warmup_steps; none when 0),
    then x gamma at each milestone reached (torch's MultiStepLR)."""
    bounds = jnp.asarray(tuple(milestones) or (2**31 - 1,), jnp.int32)

    def schedule(step):
        step = jnp.asarray(step, jnp.int32)
        warm = jnp.minimum((step + 1).astype(jnp.float32) / max(warmup_steps, 1), 1.0)
        decays = jnp.sum(step >= bounds).astype(jnp.float32)
        return lr * warm * gamma**decays

    return schedule
