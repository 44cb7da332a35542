"""Random-access data sources and per-element transforms for grain pipelines.

Randomness in transforms comes only from the per-element `np.random.Generator` that grain's
`random_map` hands in (seeded from the pipeline seed and the element index), so batch k is the
same whatever the worker count.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from bmocap_jax.data.humanml3d import Clip


@dataclasses.dataclass
class FeatureClips:
    """Whole clips' features in memory: element i -> {'features': (T, D), 'length', 'index',
    'source'}."""

    features: list[np.ndarray]
    ids: list[str]
    source: int = 0  # 0 real, 1 synthetic (carried into batches for per-source weights)

    @classmethod
    def from_clips(
        cls, clips: Sequence[Clip], source: int = 0, min_frames: int = 1
    ) -> FeatureClips:
        kept = [c for c in clips if c.features is not None and c.features.shape[0] >= min_frames]
        return cls([np.asarray(c.features, np.float32) for c in kept], [c.id for c in kept], source)

    def __len__(self) -> int:
        return len(self.features)

    def __getitem__(self, index: int) -> dict:
        feats = self.features[index]
        return {
            "features": feats,
            "length": np.int32(feats.shape[0]),
            "index": np.int32(index),
            "source": np.int32(self.source),
        }


@dataclasses.dataclass(frozen=True)
class RandomWindow:
    """Crop a uniformly placed window of `window` frames (clips must be at least that long)."""

    window: int

    def __call__(self, element: dict, rng: np.random.Generator) -> dict:
        feats = element["features"]
        start = int(rng.integers(0, feats.shape[0] - self.window + 1))
        return {**element, "features": feats[start : start + self.window], "start": np.int32(start)}


@dataclasses.dataclass(frozen=True)
class Normalize:
    """(x - mean) / std on the 'features' entry (numpy, host side)."""

    mean: np.ndarray
    std: np.ndarray

    def __call__(self, element: dict) -> dict:
        return {
            **element,
            "features": ((element["features"] - self.mean) / self.std).astype(np.float32),
        }


def pad_clips(
    arrays: Sequence[np.ndarray], length: int | None = None, multiple: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Stack (T_i, ...) arrays into (B, T, ...) zero-padded plus a (B, T) boolean mask.

    T is `length` if given, else the longest clip rounded up to a multiple of `multiple`.
    """
    longest = max(a.shape[0] for a in arrays)
    if length is None:
        length = -(-longest // multiple) * multiple
    if longest > length:
        raise ValueError(f"a clip has {longest} frames, more than the padded length {length}")
    out = np.zeros((len(arrays), length) + arrays[0].shape[1:], np.float32)
    mask = np.zeros((len(arrays), length), bool)
    for i, a in enumerate(arrays):
        out[i, : a.shape[0]] = a
        mask[i, : a.shape[0]] = True
    return out, mask


def bucket_length(n: int, bucket: int = 64) -> int:
    """Round up to a multiple of `bucket` (few distinct padded shapes, few compiles)."""
    return -(-n // bucket) * bucket


@dataclasses.dataclass(frozen=True)
class RandomPaddedWindow:
    """A window of uniform length in [min_window, max_window] (cut to the clip), starting at the
    clip's first row with probability `start_probability`, else at a uniform start; zero-padded
    to max_window rows with a boolean mask."""

    min_window: int
    max_window: int
    start_probability: float = 0.0

    def __call__(self, element: dict, rng: np.random.Generator) -> dict:
        feats = element["features"]
        n = feats.shape[0]
        length = min(n, int(rng.integers(self.min_window, self.max_window + 1)))
        at_start = self.start_probability > 0 and rng.random() < self.start_probability
        start = 0 if at_start else int(rng.integers(0, n - length + 1))
        out = np.zeros((self.max_window, feats.shape[1]), np.float32)
        out[:length] = feats[start : start + length]
        mask = np.arange(self.max_window) < length
        return {"features": out, "mask": mask}
