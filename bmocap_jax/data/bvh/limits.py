"""Bounds on what one BVH file (or an option) may make the importer allocate.

A BVH header is a few numbers that decide array sizes (frames, joints, the frame time through
resampling); each is checked against `BvhLimits` before anything that large is built, and an
excess raises DataError naming the file, the limit and how to raise it.
"""

from __future__ import annotations

import dataclasses
import math

from bmocap_jax.errors import ConfigError, DataError


@dataclasses.dataclass(frozen=True)
class BvhLimits:
    """Largest BVH input accepted (every default is far above the real CMU and iClone files).

    max_frames: frames the importer produces (after resampling; the file's rate when not
    resampling). max_joints: hierarchy nodes, End Sites included. max_depth: nesting levels
    of the hierarchy. max_values: frames x nodes of the file's motion and of the resampled
    motion (each entry holds a rotation and a translation, ~200-300 bytes of work memory).
    """

    max_frames: int = 100_000
    max_joints: int = 1_000
    max_depth: int = 100
    max_values: int = 10_000_000

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(
                    f"BVH limit {field.name} must be a positive integer, got {value!r}"
                )


DEFAULT_LIMITS = BvhLimits()

# The command-line flag that sets each limit, and its help text.
LIMIT_FLAGS = {f.name: "--" + f.name.replace("_", "-") for f in dataclasses.fields(BvhLimits)}
LIMIT_HELP = {
    "max_frames": "most frames produced from one BVH file, after resampling",
    "max_joints": "most hierarchy nodes (End Sites included) of one BVH file",
    "max_depth": "deepest hierarchy nesting of one BVH file",
    "max_values": "most frames x hierarchy nodes of one BVH file, before or after resampling",
}


def limits_with(limits: BvhLimits | None = None, **overrides: int | None) -> BvhLimits:
    """`limits` (default DEFAULT_LIMITS) with the overrides that are not None."""
    base = DEFAULT_LIMITS if limits is None else limits
    given = {k: v for k, v in overrides.items() if v is not None}
    return dataclasses.replace(base, **given) if given else base


def exceeded(where: str, what: str, value: float, name: str, limit: int) -> DataError:
    """DataError '<where>: <what> is <value>, more than the limit <name> = <limit>' and how to
    raise it."""
    shown = f"{value:.4g}" if isinstance(value, float) else str(value)
    return DataError(
        f"{where}: {what} is {shown}, more than the limit {name} = {limit} "
        f"(raise it with {LIMIT_FLAGS[name]}, or limits=BvhLimits({name}=...) in Python)"
    )


def check_count(where: str, what: str, value: float, name: str, limits: BvhLimits) -> None:
    """Raise `exceeded` unless value <= the limit `name` of `limits` (NaN never passes)."""
    limit = getattr(limits, name)
    if not value <= limit:
        raise exceeded(where, what, value, name, limit)


def positive_finite(value: object, name: str) -> float:
    """`value` as a float that is finite and > 0, else ConfigError naming `name`."""
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a finite positive number, got {value!r}") from None
    if isinstance(value, bool) or not (math.isfinite(number) and number > 0):
        raise ConfigError(f"{name} must be a finite positive number, got {value!r}")
    return number
