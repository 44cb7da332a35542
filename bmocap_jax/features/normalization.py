"""Feature normalisation statistics as an immutable pytree (no file IO here).

`Normalizer(mean, std)` is the plain z-score used with HumanML3D's Mean.npy/Std.npy.
`Normalizer.evaluator_scaled(mean, std)` is the variant the T2M evaluator and T2M-GPT use:
the std of the root features [0:4] and of the foot contacts [259:263] divided by
`feat_bias` (5 in their options; 25 reproduces the documented double-division bug).
"""

from __future__ import annotations

import hashlib

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax.features.humanml3d import LAYOUT

Array = jax.Array


@flax.struct.dataclass
class Normalizer:
    mean: Array  # (D,)
    std: Array  # (D,), positive

    def normalize(self, x: Array) -> Array:
        return (x - self.mean) / self.std

    def denormalize(self, x: Array) -> Array:
        return x * self.std + self.mean

    @classmethod
    def create(cls, mean, std) -> Normalizer:
        mean = jnp.asarray(mean, jnp.float32)
        std = jnp.asarray(std, jnp.float32)
        if mean.shape != std.shape or mean.ndim != 1:
            raise ValueError(
                f"mean and std must be equal 1-D shapes, got {mean.shape} and {std.shape}"
            )
        return cls(mean, std)

    @classmethod
    def evaluator_scaled(cls, mean, std, feat_bias: float = 5.0) -> Normalizer:
        """Root and foot-contact std divided by feat_bias (the T2M evaluator's meta stats)."""
        std = np.array(std, np.float32, copy=True)
        std[LAYOUT.root] /= feat_bias
        std[LAYOUT.foot_contact] /= feat_bias
        return cls.create(mean, std)

    @classmethod
    def identity(cls, dim: int = LAYOUT.dim) -> Normalizer:
        return cls(jnp.zeros((dim,), jnp.float32), jnp.ones((dim,), jnp.float32))

    def fingerprint(self) -> str:
        """Short hash of the statistics, stored with checkpoints to catch mismatches."""
        h = hashlib.sha256(np.asarray(self.mean, np.float32).tobytes())
        h.update(np.asarray(self.std, np.float32).tobytes())
        return h.hexdigest()[:16]


def group_averaged_stats(
    features: np.ndarray, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Mean per dimension and std averaged within each feature group, as HumanML3D computes
    Mean.npy/Std.npy. features (N, D) or (B, T, D) with an optional boolean mask (B, T)."""
    x = np.asarray(features)
    if mask is not None:
        x = x[np.asarray(mask, bool)]
    return group_averaged_stats_from_moments(feature_moments(x))


def feature_moments(features: np.ndarray) -> dict:
    """{'count', 'mean', 'm2'} of the rows of (..., D) features (float64; m2 = sum of squared
    deviations): a part of a dataset's statistics, merged with `merge_moments`."""
    x = np.asarray(features).reshape(-1, np.shape(features)[-1])
    mean = x.sum(axis=0, dtype=np.float64) / max(len(x), 1)
    m2 = np.zeros(x.shape[-1])
    for start in range(0, len(x), 4096):  # float64 deviations, a cache-sized block at a time
        d = x[start : start + 4096].astype(np.float64) - mean
        m2 += np.einsum("ij,ij->j", d, d)
    return {"count": int(x.shape[0]), "mean": mean, "m2": m2}


def merge_moments(parts) -> dict:
    """The moments of the union of the parts (Chan et al.'s pairwise update, in the given order)."""
    parts = list(parts)
    mean = np.zeros_like(np.asarray(parts[0]["mean"], np.float64))
    count, m2 = 0, np.zeros_like(mean)
    for part in parts:
        n = int(part["count"])
        if n == 0:
            continue
        delta = np.asarray(part["mean"], np.float64) - mean
        total = count + n
        mean = mean + delta * (n / total)
        m2 = m2 + np.asarray(part["m2"], np.float64) + delta**2 * (count * n / total)
        count = total
    return {"count": count, "mean": mean, "m2": m2}


def group_averaged_stats_from_moments(moments: dict) -> tuple[np.ndarray, np.ndarray]:
    """`group_averaged_stats` of a dataset from its merged `feature_moments`."""
    mean = np.asarray(moments["mean"], np.float64)
    std = np.sqrt(np.asarray(moments["m2"], np.float64) / max(int(moments["count"]), 1))
    for sl in LAYOUT.groups().values():
        std[sl] = std[sl].mean()
    std = np.where(std < 1e-8, 1.0, std)  # constant groups (e.g. all-contact data) stay finite
    return mean.astype(np.float32), std.astype(np.float32)
