"""Learning-rate schedules shared by the training steps (pure, jit-able functions of the step)."""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np


def resolve_milestones(
    milestones: Sequence[int], fractions: Sequence[float], total_steps: int
) -> tuple[int, ...]:
    """Absolute milestones plus round(f x total_steps) for each fraction, sorted, unique."""
    derived = [int(round(f * total_steps)) for f in fractions]
    return tuple(sorted(set(int(m) for m in milestones) | set(derived)))


NO_MILESTONE = 2**31 - 1  # a milestone no step reaches (an empty list as a fixed-shape array)


def warmup_multistep(
    lr: float, warmup_steps: int, milestones: Sequence[int], gamma: float
):
    """Linear warm-up to lr over `warmup_steps` (lr x (s + 1) / warmup_steps; none when 0),
    then x gamma at each milestone reached (torch's MultiStepLR)."""
    values = warmup_multistep_values(lr, warmup_steps, milestones, gamma)
    return lambda step: warmup_multistep_rate(step, **values)


def warmup_multistep_values(
    lr: float, warmup_steps: int, milestones: Sequence[int], gamma: float
) -> dict:
    """The schedule's settings as arrays (`warmup_multistep_rate`'s keyword arguments): given
    to a jitted step as an argument, runs that differ only in them share one program."""
    return {
        "lr": np.float32(lr),
        "warmup_steps": np.int32(warmup_steps),
        "milestones": _padded(milestones),
        "gamma": np.float32(gamma),
    }


def _padded(milestones: Sequence[int]) -> np.ndarray:
    """Milestones padded with NO_MILESTONE to a multiple of 4: one array shape for most configs."""
    out = np.full(-(-max(len(milestones), 1) // 4) * 4, NO_MILESTONE, np.int32)
    out[: len(milestones)] = milestones
    return out


def warmup_multistep_rate(step, *, lr, warmup_steps, milestones, gamma):
    """The rate of `warmup_multistep` at `step`; every setting may be a traced array."""
    step = jnp.asarray(step, jnp.int32)
    warm = jnp.minimum(
        (step + 1).astype(jnp.float32) / jnp.maximum(warmup_steps, 1).astype(jnp.float32), 1.0
    )
    decays = jnp.sum(step >= milestones).astype(jnp.float32)
    return lr * warm * gamma**decays
