"""TrainState: everything that determines the next step, as one pytree."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax


@flax.struct.dataclass
class TrainState:
    """step, params, optimizer state and every mutable Flax collection (e.g. the VQ codebook)."""

    step: jax.Array  # int32 scalar
    params: Any
    opt_state: Any
    collections: Any  # dict of collection name -> pytree

    @classmethod
    def create(cls, params, tx: optax.GradientTransformation, collections=None) -> TrainState:
        return cls(
            step=jnp.zeros((), jnp.int32),
            params=params,
            opt_state=tx.init(params),
            collections={} if collections is None else collections,
        )

    def apply_gradients(
        self, grads, tx: optax.GradientTransformation, collections=None
    ) -> TrainState:
        updates, opt_state = tx.update(grads, self.opt_state, self.params)
        return self.replace(
            step=self.step + 1,
            params=optax.apply_updates(self.params, updates),
            opt_state=opt_state,
            collections=self.collections if collections is None else collections,
        )

    def variables(self) -> dict:
        """The Flax variables dict {'params': ..., **collections}."""
        return {"params": self.params, **self.collections}


def count_params(params) -> int:
    return int(sum(x.size for x in jax.tree.leaves(params)))
