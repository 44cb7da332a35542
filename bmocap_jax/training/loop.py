"""The step loop the training drivers share: batches -> sharded jitted step -> JSONL log and
progress bar -> checkpoints. The drivers build the step, the state and the checkpoint contents."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import jax
from jax.sharding import Mesh

from bmocap_jax.training import sharding
from bmocap_jax.training.logging import JsonlLogger


def run_steps(
    step_fn: Callable,
    state,
    iterator: Iterator,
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
):
    """Run steps start..end-1; log every `log_every`, `save(step, state, iterator state)` every
    `checkpoint_every` and at the end. Returns (state, the last logged metrics)."""
    from tqdm import tqdm

    last: dict = {}
    t0 = time.perf_counter()
    with JsonlLogger(log_path) as log:
        bar = tqdm(range(start, end), desc=desc, disable=not progress, initial=start, total=end)
        for step in bar:
            batch = next(iterator)
            batch = sharding.put_batch({k: batch[k] for k in batch_keys}, mesh)
            state, metrics = step_fn(state, batch, *step_args)
            if mesh.size > 1:
                jax.block_until_ready(metrics)  # multi-device CPU collectives must not pile up
            done = step + 1
            if done % log_every == 0 or done == end:
                last = {k: float(v) for k, v in jax.device_get(metrics).items()}
                last["step"] = done
                last["seconds"] = time.perf_counter() - t0
                log.log(last)
                bar.set_postfix(postfix(last))
            if done % checkpoint_every == 0 or done == end:
                save(done, state, iterator.get_state())
    return state, last
