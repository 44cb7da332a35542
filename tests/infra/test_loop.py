"""Direct tests of bmocap_jax.infra.loop.run_steps with a tiny pure step (a running sum)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax.infra import loop, sharding
from bmocap_jax.infra.logging import read_jsonl


class CountingIterator:
    """Batch at position p: x = [p, 1] (sum p + 1), plus a key the step must not see."""

    def __init__(self, position: int = 0):
        self.position = position

    def __iter__(self):
        return self

    def __next__(self):
        p = self.position
        self.position += 1
        return {"x": np.array([p, 1.0], np.float32), "unused": "not an array"}

    def get_state(self) -> dict:
        return {"position": self.position}


@jax.jit
def _sum_step(state, batch, scale):
    state = state + scale * jnp.sum(batch["x"])
    return state, {"total": state, "batch_sum": jnp.sum(batch["x"])}


def batch_total(p: int) -> float:
    return p + 1.0


class Recorder:
    def __init__(self, mesh):
        self.mesh = mesh
        self.calls = []
        self.saves = []
        self.postfixes = []

    def step(self, state, batch, *args):
        assert set(batch) == {"x"}
        assert batch["x"].sharding == sharding.batch_sharded(self.mesh)
        self.calls.append(float(jax.device_get(batch["x"])[0]))  # explicit: the loop guards
        return _sum_step(state, batch, *args)

    def save(self, step, state, iterator_state):
        self.saves.append((step, float(state), dict(iterator_state)))

    def postfix(self, metrics):
        self.postfixes.append(dict(metrics))
        return {"total": metrics["total"]}


def run(tmp_path, *, start, end, log_every, checkpoint_every, s0=100.0, scale=1.0):
    mesh = sharding.make_mesh(1)
    rec = Recorder(mesh)
    state, last = loop.run_steps(
        rec.step,
        jnp.float32(s0),
        CountingIterator(start),
        mesh,
        start=start,
        end=end,
        batch_keys=("x",),
        log_path=tmp_path / "logs" / "train.jsonl",
        log_every=log_every,
        checkpoint_every=checkpoint_every,
        save=rec.save,
        postfix=rec.postfix,
        desc="test",
        progress=False,
        step_args=(jnp.float32(scale),),
    )
    return rec, state, last


def total_after(done, start, s0=100.0, scale=1.0):
    return s0 + scale * sum(batch_total(p) for p in range(start, done))


def test_resumed_run_steps_logs_and_saves(tmp_path):
    start, end = 3, 10
    rec, state, last = run(tmp_path, start=start, end=end, log_every=3, checkpoint_every=4)

    # exactly steps start..end-1 ran, in order, one batch each
    assert rec.calls == [float(p) for p in range(start, end)]
    assert float(state) == pytest.approx(total_after(end, start))

    # logs at every 3rd completed step and at the end
    records = read_jsonl(tmp_path / "logs" / "train.jsonl")
    assert [r["step"] for r in records] == [6, 9, 10]
    for r in records:
        assert r["total"] == pytest.approx(total_after(r["step"], start))
        assert r["batch_sum"] == pytest.approx(batch_total(r["step"] - 1))
        assert set(r) == {"step", "seconds", "total", "batch_sum"}
    seconds = [r["seconds"] for r in records]
    assert seconds == sorted(seconds) and seconds[0] >= 0

    # the last metrics are the last logged line; postfix saw every logged line
    assert last == records[-1]
    assert [p["step"] for p in rec.postfixes] == [6, 9, 10]

    # saves every 4th completed step and at the end, with the iterator positioned after that step
    assert [(s, it) for s, _, it in rec.saves] == [
        (4, {"position": 4}),
        (8, {"position": 8}),
        (10, {"position": 10}),
    ]
    for step, total, _ in rec.saves:
        assert total == pytest.approx(total_after(step, start))


def test_end_on_a_multiple_logs_and_saves_once(tmp_path):
    rec, state, last = run(
        tmp_path, start=0, end=4, log_every=2, checkpoint_every=2, s0=0.0, scale=2.0
    )
    records = read_jsonl(tmp_path / "logs" / "train.jsonl")
    assert [r["step"] for r in records] == [2, 4]
    assert [s for s, _, _ in rec.saves] == [2, 4]
    # 2 * ((0+1) + (1+1) + (2+1) + (3+1)) = 20
    assert float(state) == pytest.approx(20.0)
    assert last["total"] == pytest.approx(20.0) and last["step"] == 4


def test_log_is_appended_to(tmp_path):
    log = tmp_path / "logs" / "train.jsonl"
    log.parent.mkdir()
    log.write_text('{"step": 1, "total": -1.0}\n')
    run(tmp_path, start=1, end=3, log_every=1, checkpoint_every=100)
    assert [r["step"] for r in read_jsonl(log)] == [1, 2, 3]
    assert read_jsonl(log)[0]["total"] == -1.0


def test_no_steps_when_start_equals_end(tmp_path):
    rec, state, last = run(tmp_path, start=5, end=5, log_every=1, checkpoint_every=1)
    assert rec.calls == [] and rec.saves == []
    assert float(state) == 100.0 and last == {}
    assert read_jsonl(tmp_path / "logs" / "train.jsonl") == []


# --- keywords for multi-part runs: total, log_fields, require_finite, evaluate ---


def run_part(tmp_path, *, start, end, total, log_every=100, checkpoint_every=100, **kwargs):
    mesh = sharding.make_mesh(1)
    rec = Recorder(mesh)
    state, last = loop.run_steps(
        rec.step,
        jnp.float32(0.0),
        CountingIterator(start),
        mesh,
        start=start,
        end=end,
        batch_keys=("x",),
        log_path=tmp_path / "log.jsonl",
        log_every=log_every,
        checkpoint_every=checkpoint_every,
        save=rec.save,
        postfix=rec.postfix,
        desc="part",
        progress=False,
        step_args=(jnp.float32(1.0),),
        total=total,
        **kwargs,
    )
    return rec, state, last


def test_total_moves_the_forced_log_and_save_to_the_run_end(tmp_path):
    # first part of a run of 6 steps: 0..3, nothing forced at its own end
    rec, state, last = run_part(
        tmp_path, start=0, end=4, total=6, log_every=3, log_fields={"stage": "a"}
    )
    assert [s for s, _, _ in rec.saves] == []
    assert float(state) == pytest.approx(total_after(4, 0, s0=0.0))
    assert last["step"] == 3 and last["stage"] == "a"  # the last logged line, not step 4
    # second part 4..5 reaches total: logged and saved there
    rec, state, last = run_part(
        tmp_path, start=4, end=6, total=6, log_every=3, log_fields={"stage": "b"}
    )
    assert [(s, it) for s, _, it in rec.saves] == [(6, {"position": 6})]
    records = read_jsonl(tmp_path / "log.jsonl")
    assert [(r["step"], r["stage"]) for r in records] == [(3, "a"), (6, "b")]


def test_require_finite_raises_data_error_at_the_diverged_step(tmp_path):
    from bmocap_jax.errors import DataError

    mesh = sharding.make_mesh(1)

    @jax.jit  # the loop's steps are jitted (an eager step's constants would be transfers)
    def step(state, batch):
        state = state + 1.0
        return state, {"loss": jnp.where(state >= 3.0, jnp.nan, state)}

    with pytest.raises(DataError, match=r"diverged at step 3 \(loss nan\)"):
        loop.run_steps(
            step,
            jnp.float32(0.0),
            CountingIterator(),
            mesh,
            start=0,
            end=10,
            batch_keys=("x",),
            log_path=tmp_path / "log.jsonl",
            log_every=1,
            checkpoint_every=100,
            save=lambda *a: None,
            postfix=dict,
            desc="t",
            progress=False,
            require_finite="loss",
        )
    assert [r["step"] for r in read_jsonl(tmp_path / "log.jsonl")] == [1, 2]


def test_evaluate_every_and_at_total(tmp_path):
    calls = []

    def evaluate(step, state):
        calls.append((step, float(state)))
        return {"eval_total": float(state)} if step != 4 else {}  # an empty result is not logged

    rec, _, _ = run_part(
        tmp_path, start=0, end=5, total=5, log_every=100, evaluate=evaluate, evaluate_every=2
    )
    assert [s for s, _ in calls] == [2, 4, 5]
    for step, value in calls:
        assert value == pytest.approx(total_after(step, 0, s0=0.0))
    records = read_jsonl(tmp_path / "log.jsonl")
    evals = [r for r in records if "eval_total" in r]
    assert [r["step"] for r in evals] == [2, 5]
    # evaluate_every=0: only at total
    calls.clear()
    run_part(tmp_path / "b", start=0, end=3, total=3, evaluate=evaluate)
    assert [s for s, _ in calls] == [3]


def test_scalar_batch_entries_are_replicated(tmp_path):
    mesh = sharding.make_mesh(1)
    seen = {}

    class WithScalar(CountingIterator):
        def __next__(self):
            batch = super().__next__()
            batch["weight"] = np.float32(0.5)
            return batch

    def step(state, batch):
        seen["x"], seen["weight"] = batch["x"].sharding, batch["weight"].sharding
        return state + batch["weight"] * jnp.sum(batch["x"]), {"s": state}

    state, _ = loop.run_steps(
        step,
        jnp.float32(0.0),
        WithScalar(),
        mesh,
        start=0,
        end=2,
        batch_keys=("x", "weight"),
        log_path=tmp_path / "log.jsonl",
        log_every=1,
        checkpoint_every=100,
        save=lambda *a: None,
        postfix=dict,
        desc="t",
        progress=False,
    )
    assert seen["x"] == sharding.batch_sharded(mesh) and seen["weight"] == sharding.replicated(mesh)
    assert float(state) == pytest.approx(0.5 * (1.0 + 2.0))


def test_steps_run_under_a_transfer_guard(tmp_path):
    """Inside the loop a step may not move data implicitly: a host array handed to the step
    (here as a step argument) is refused, the same step with it on device runs."""
    mesh = sharding.make_mesh(1)
    common = dict(
        start=0, end=2, batch_keys=("x",), log_path=tmp_path / "log.jsonl", log_every=1,
        checkpoint_every=10, save=lambda *a: None, postfix=lambda m: {}, desc="t",
        progress=False,
    )
    with pytest.raises(jax.errors.JaxRuntimeError, match="Disallowed host-to-device"):
        loop.run_steps(_sum_step, jnp.float32(0.0), CountingIterator(), mesh,
                       step_args=(np.float32(1.0),), **common)
    state, last = loop.run_steps(_sum_step, jnp.float32(0.0), CountingIterator(), mesh,
                                 step_args=(jnp.float32(1.0),), **common)
    assert float(state) == batch_total(0) + batch_total(1) == last["total"]
