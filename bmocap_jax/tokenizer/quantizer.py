"""EMA vector quantizer with dead-code reset, its whole state in the 'codebook' collection.
State and training-call steps: docs/tokenizer.md#the-quantizer-and-its-state.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

Array = jax.Array


def nearest_code(x: Array, codewords: Array, chunk_size: int = 4096) -> tuple[Array, Array]:
    """Index (N,) and squared distance (N,) of the nearest codeword for each row of x (N, D).

    Distances ||x||^2 - 2 x.c + ||c||^2 are computed over chunks of `chunk_size` codes with a
    running minimum, so memory is N x chunk_size; ties go to the lowest index.
    """
    k, d = codewords.shape
    chunk = min(chunk_size, k)
    pad = (-k) % chunk
    padded = (
        jnp.concatenate([codewords, jnp.zeros((pad, d), codewords.dtype)]) if pad else codewords
    )
    valid = jnp.arange(k + pad) < k
    chunks = padded.reshape(-1, chunk, d)
    valid = valid.reshape(-1, chunk)
    x_sq = jnp.sum(x * x, axis=-1, keepdims=True)

    def body(carry, inputs):
        best_d, best_i = carry
        c, ok, offset = inputs
        dist = x_sq - 2.0 * x @ c.T + jnp.sum(c * c, axis=-1)[None, :]
        dist = jnp.where(ok[None, :], dist, jnp.inf)
        i = jnp.argmin(dist, axis=-1)
        dmin = jnp.take_along_axis(dist, i[:, None], axis=-1)[:, 0]
        better = dmin < best_d
        return (jnp.where(better, dmin, best_d), jnp.where(better, i + offset, best_i)), None

    init = (jnp.full((x.shape[0],), jnp.inf, x.dtype), jnp.zeros((x.shape[0],), jnp.int32))
    offsets = jnp.arange(chunks.shape[0], dtype=jnp.int32) * chunk
    (dist, idx), _ = jax.lax.scan(body, init, (chunks, valid, offsets))
    return idx, dist


def candidate_rows(x: Array, weights: Array, num_codes: int, key: Array) -> Array:
    """T2M-GPT's reset/initialisation candidates, generalised to padded batches.

    The valid rows of x (N, D) in order, x_0..x_{n-1}; candidate k is x_{k mod n}. When there
    are fewer valid rows than codes (n < K) every candidate gets N(0, (0.01 / sqrt(D))^2) noise,
    as T2M-GPT adds it to every copy of its tiled batch; when n >= K they are exactly x_0..x_{K-1}.
    """
    order = jnp.argsort(-(weights > 0).astype(jnp.int32), stable=True)  # valid rows first, in order
    n_valid = jnp.maximum(jnp.sum(weights > 0), 1)
    rows = x[order][jnp.arange(num_codes) % n_valid]
    noise = jax.random.normal(key, rows.shape, x.dtype) * (0.01 / jnp.sqrt(x.shape[-1]))
    return jnp.where(n_valid < num_codes, rows + noise, rows)


def reset_candidates(flat: Array, weights: Array, num_codes: int, key: Array,
                     source: str = "batch") -> Array:
    """(num_codes, D) replacement rows: 'batch' is `candidate_rows` (T2M-GPT's); 'random' draws
    valid rows at random (with the same small noise)."""
    if source == "batch":
        return candidate_rows(flat, weights, num_codes, key)
    if source != "random":
        raise ValueError(f"reset_source must be 'batch' or 'random', got {source!r}")
    p = (weights > 0).astype(flat.dtype)
    rows = jax.random.choice(key, flat.shape[0], (num_codes,), p=p / jnp.maximum(jnp.sum(p), 1.0))
    noise = jax.random.normal(jax.random.fold_in(key, 1), (num_codes, flat.shape[1]), flat.dtype)
    return flat[rows] + noise * (0.01 / jnp.sqrt(flat.shape[1]))


def code_histogram(idx: Array, weights: Array, num_codes: int) -> Array:
    return jax.ops.segment_sum(weights, idx, num_segments=num_codes)


def perplexity_from_counts(counts: Array) -> Array:
    p = counts / jnp.maximum(jnp.sum(counts), 1e-12)
    return jnp.exp(-jnp.sum(p * jnp.log(p + 1e-7)))


class EMAQuantizer(nn.Module):
    num_codes: int = 512
    code_dim: int = 512
    mu: float = 0.99
    reset_threshold: float = 1.0
    reset_every: int = 1
    reset_source: str = "batch"  # 'batch' (T2M-GPT) or 'random'
    reset_stats: bool = False
    chunk_size: int = 4096

    def setup(self):
        k, d = self.num_codes, self.code_dim
        self.codewords = self.variable("codebook", "codewords", jnp.zeros, (k, d), jnp.float32)
        self.ema_sum = self.variable("codebook", "ema_sum", jnp.zeros, (k, d), jnp.float32)
        self.ema_count = self.variable("codebook", "ema_count", jnp.zeros, (k,), jnp.float32)
        self.initialized = self.variable("codebook", "initialized", lambda: jnp.zeros((), bool))

    def lookup(self, idx: Array) -> Array:
        return jnp.take(self.codewords.value, idx, axis=0)

    def quantize(self, z: Array) -> Array:
        """(..., D) latents -> (...,) int32 code indices (no state change); the search is
        float32 whatever the latents' dtype."""
        flat = z.reshape(-1, z.shape[-1]).astype(jnp.float32)
        idx, _ = nearest_code(flat, self.codewords.value, self.chunk_size)
        return idx.reshape(z.shape[:-1])

    def __call__(
        self,
        z: Array,
        mask: Array | None = None,
        train: bool = False,
        step: Array | None = None,
        latent_weights: Array | None = None,
    ):
        """z (B, T', D) -> (quantised with straight-through (B, T', D), aux dict).

        `latent_weights` (B, T') scale each latent's share of the commitment loss and of the EMA
        statistics (and a weight of 0 keeps a latent out of the reset candidates); the code-use
        metrics always count every valid latent once. The search, the losses and the EMA
        statistics are float32 whatever z's dtype; the quantised output has z's dtype."""
        flat = z.reshape(-1, z.shape[-1]).astype(jnp.float32)
        valid = (
            jnp.ones((flat.shape[0],), flat.dtype)
            if mask is None
            else mask.reshape(-1).astype(flat.dtype)
        )
        weights = valid if latent_weights is None else valid * latent_weights.reshape(-1)
        if train:
            self._maybe_initialize(flat, weights)
        codewords = self.codewords.value
        idx, _ = nearest_code(flat, codewords, self.chunk_size)
        q = jnp.take(codewords, idx, axis=0)
        denom = jnp.maximum(jnp.sum(weights), 1.0) * flat.shape[-1]
        commit = jnp.sum(weights[:, None] * (flat - jax.lax.stop_gradient(q)) ** 2) / denom
        used = code_histogram(idx, valid, self.num_codes)
        aux = {
            "codes": idx.reshape(z.shape[:-1]),
            "commit_loss": commit,
            "perplexity": perplexity_from_counts(used),
            "batch_codes_used": jnp.sum(used > 0),
        }
        if train:
            counts = (
                used if latent_weights is None else code_histogram(idx, weights, self.num_codes)
            )
            aux.update(self._ema_update(jax.lax.stop_gradient(flat), weights, idx, counts, step))
        out = flat + jax.lax.stop_gradient(q - flat)
        return out.reshape(z.shape).astype(z.dtype), aux

    def _candidates(self, flat: Array, weights: Array) -> Array:
        key = self.make_rng("quantizer")
        return reset_candidates(flat, weights, self.num_codes, key, self.reset_source)

    def _maybe_initialize(self, flat: Array, weights: Array) -> None:
        """The first training batch's candidates become the codebook (computed only then)."""
        key = self.make_rng("quantizer")

        def fresh(flat, weights, key, *_):
            cand = reset_candidates(flat, weights, self.num_codes, key, self.reset_source)
            return cand, cand, jnp.ones((self.num_codes,), jnp.float32)

        def keep(flat, weights, key, codewords, ema_sum, ema_count):
            return codewords, ema_sum, ema_count

        state = (self.codewords.value, self.ema_sum.value, self.ema_count.value)
        cw, es, ec = jax.lax.cond(self.initialized.value, keep, fresh, flat, weights, key, *state)
        self.codewords.value, self.ema_sum.value, self.ema_count.value = cw, es, ec
        self.initialized.value = jnp.ones((), bool)

    def _ema_update(self, flat, weights, idx, counts, step) -> dict:
        sums = jax.ops.segment_sum(flat * weights[:, None], idx, num_segments=self.num_codes)
        mu = self.mu
        ema_sum = mu * self.ema_sum.value + (1.0 - mu) * sums
        ema_count = mu * self.ema_count.value + (1.0 - mu) * counts
        alive = ema_count >= self.reset_threshold
        step = jnp.zeros((), jnp.int32) if step is None else step
        reset_now = (step % self.reset_every) == 0
        dead = jnp.logical_and(~alive, reset_now)
        cand = self._candidates(flat, weights)
        mean = ema_sum / jnp.maximum(ema_count, 1e-12)[:, None]
        # live codes follow their EMA mean; dead ones are replaced now, or kept until a reset step
        codewords = jnp.where(
            alive[:, None], mean, jnp.where(dead[:, None], cand, self.codewords.value)
        )
        if self.reset_stats:
            ema_sum = jnp.where(dead[:, None], cand, ema_sum)
            ema_count = jnp.where(dead, 1.0, ema_count)
        self.codewords.value = codewords
        self.ema_sum.value = ema_sum
        self.ema_count.value = ema_count
        return {"dead_codes_reset": jnp.sum(dead), "active_codes": jnp.sum(alive)}
