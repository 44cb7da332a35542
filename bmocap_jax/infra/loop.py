"""The step loop the training drivers share: batches -> sharded jitted step -> JSONL log and
progress bar -> (optional evaluation) -> checkpoints. The drivers build the step, the state, the
batch source and the checkpoint contents."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Protocol

import jax
from jax.sharding import Mesh

from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.infra import distributed, host_memory, sharding
from bmocap_jax.infra.logging import JsonlLogger


class _Silent:
    """The log of a process other than process 0: all processes compute the same metrics."""

    def log(self, record: dict) -> None:
        pass


class BatchSource(Protocol):
    """What the loop reads batches from: a grain iterator, or any object with these two."""

    def __next__(self) -> dict: ...

    def get_state(self) -> dict: ...


def compile_ahead(jitted, *args):
    """`jitted` compiled for `args` (arrays or jax.ShapeDtypeStruct), then the compiler's freed
    heap handed back (`host_memory`). Called before a run's train state exists, the compiler's
    peak memory and the state's do not add up. A second call with the same shapes is a cache hit.
    (Calling `jitted` itself would compile again: its call cache is not the AOT one.)"""
    compiled = jitted.lower(*args).compile()
    host_memory.release_free_memory()
    return compiled


KEEP_PROGRAM_MAX_BYTES = 64 * 2**20


def build_state(jitted, key, *static):
    """`jitted(key, *static)`, a train state's builder with static args after the key.

    Under a trace (jax.eval_shape, jit) it is part of that trace. Otherwise the program is
    compiled ahead (`compile_ahead`: the compiler's freed heap handed back before it runs). One
    that builds more than KEEP_PROGRAM_MAX_BYTES of state (a real run, which builds one) is then
    dropped with jax's caches of it (`jitted.clear_cache()`; at the tokenizer's paper widths
    60-80 MB of code held for the whole run); smaller ones stay cached for the next key (tests,
    sweeps, other seeds)."""
    if isinstance(key, jax.core.Tracer):
        return jitted(key, *static)
    if _state_bytes(jitted, _spec(key), *static) <= KEEP_PROGRAM_MAX_BYTES:
        return _kept_program(jitted, _spec(key), *static)(key)
    program = _compile_builder(jitted, _spec(key), *static)
    state = jax.block_until_ready(program(key))
    del program
    jitted.clear_cache()
    host_memory.release_free_memory()
    return state


def _spec(key) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(key.shape, key.dtype)


def _compile_builder(jitted, key: jax.ShapeDtypeStruct, *static):
    return compile_ahead(jitted, key, *static)


_kept_program = lru_cache(maxsize=16)(_compile_builder)


@lru_cache(maxsize=64)
def _state_bytes(jitted, key: jax.ShapeDtypeStruct, *static) -> int:
    shapes = jax.eval_shape(jitted, key, *static)
    return sum(s.size * s.dtype.itemsize for s in jax.tree.leaves(shapes))


def state_ready(state):
    """Wait until a freshly built or restored state is computed, then hand back the heap its
    building left free (`host_memory`): the memory the first step then grows into."""
    jax.block_until_ready(state)
    host_memory.release_free_memory()
    return state


def check_steps(steps: int, start: int | None, workdir: Path) -> None:
    """run.steps must be at least 1, and not below the step a resumed run is already at."""
    if steps < 1:
        raise ConfigError(f"run.steps (--steps) must be at least 1, got {steps}")
    if start is not None and steps < start:
        raise ConfigError(
            f"run.steps (--steps) {steps} is below step {start}, where the run in {workdir} "
            "already is; give at least that many steps"
        )


def run_steps(
    step_fn: Callable,
    state,
    iterator: BatchSource,
    mesh: Mesh,
    *,
    start: int,
    end: int,
    batch_keys: Sequence[str],
    log_path: Path,
    log_every: int,
    checkpoint_every: int,
    save: Callable[[int, object, dict], None],
    postfix: Callable[[dict], dict],
    desc: str,
    progress: bool = True,
    step_args: tuple = (),
    total: int | None = None,
    log_fields: dict | None = None,
    require_finite: str | None = None,
    evaluate: Callable[[int, object], dict] | None = None,
    evaluate_every: int = 0,
):
    """Run steps start..end-1; log every `log_every`, `save(step, state, iterator state)` every
    `checkpoint_every` and at the end. Returns (state, the last logged metrics).

    `total`: the step the whole run ends at when this call runs only a part of it (one stage of
    several; default `end`): the bar counts to it and only `total` is always logged and saved.
    With several processes every process runs this loop on its own rows of each batch (the
    iterator's); process 0 alone writes the log and shows the bar.
    `log_fields` are added to every logged record; a logged `require_finite` metric that is not
    finite raises DataError. `evaluate(step, state)` runs after the log every `evaluate_every`
    steps and at `total`; a non-empty result is logged as its own record.
    """
    from tqdm import tqdm

    total = end if total is None else total
    last: dict = {}
    t0 = time.perf_counter()
    primary = distributed.is_primary()  # with several processes, process 0 logs and shows
    with JsonlLogger(log_path) if primary else contextlib.nullcontext(_Silent()) as log:
        bar = tqdm(range(start, end), desc=desc, disable=not (progress and primary),
                   initial=start, total=total)
        for step in bar:
            batch = next(iterator)
            batch = sharding.put_batch({k: batch[k] for k in batch_keys}, mesh)
            with jax.transfer_guard("disallow"):  # the step's data is on device already
                state, metrics = step_fn(state, batch, *step_args)
                if mesh.size > 1:
                    jax.block_until_ready(metrics)  # multi-device CPU collectives: no pile-up
            done = step + 1
            if done % log_every == 0 or done == total:
                last = {k: float(v) for k, v in jax.device_get(metrics).items()}
                if require_finite is not None and not math.isfinite(last[require_finite]):
                    raise DataError(f"{desc} training diverged at step {done} "
                                    f"({require_finite} {last[require_finite]})")
                last.update(log_fields or {})
                last["step"] = done
                last["seconds"] = time.perf_counter() - t0
                log.log(last)
                bar.set_postfix(postfix(last))
            if evaluate is not None and (
                (evaluate_every and done % evaluate_every == 0) or done == total
            ):
                result = evaluate(done, state)
                if result:
                    log.log({"step": done, **result})
            if done % checkpoint_every == 0 or done == total:
                save(done, state, iterator.get_state())
    return state, last
