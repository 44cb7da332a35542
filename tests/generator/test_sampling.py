"""Batched sampling (forced fake logits, lm1b-style) and the Flax transformer's own invariants."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bmocap_jax.generator import gpt, sampling

V = 8  # fake vocabulary: codes 0..6, END = 7
END, PAD = 7, 99
SEQS = np.array([[3, 1, 4, 1, 5, 2],
                 [6, 6, 6, 6, 6, 6],
                 [2, 0, 2, 0, 2, 0],
                 [5, 4, 3, 2, 1, 0]], np.int32)
END_AT = np.array([3, 0, 6, 1])  # step at which each row picks END (6 = never within 6 steps)


def forced_step(state, prev, position):
    """Logits that force SEQS[b, position], or END at END_AT[b]; state counts the calls."""
    seqs, end_at = jnp.asarray(SEQS), jnp.asarray(END_AT)
    col = jnp.take(seqs, jnp.minimum(position, seqs.shape[1] - 1), axis=1)
    target = jnp.where(position == end_at, END, col)
    return 50.0 * jax.nn.one_hot(target, V), state + 1


def _run(**kw):
    fn = jax.jit(
        lambda key: sampling.sample(
            forced_step,
            jnp.zeros((), jnp.int32),
            4,
            max_tokens=6,
            end_token=END,
            pad_token=PAD,
            key=key,
            **kw,
        )
    )
    return [np.asarray(a) for a in fn(jax.random.key(0))]


def _expected(empty: str):
    tokens = np.full((4, 6), PAD, np.int32)
    lengths = np.minimum(END_AT, 6).astype(np.int32)
    for b in range(4):
        tokens[b, : lengths[b]] = SEQS[b, : lengths[b]]
    if empty == "substitute":
        tokens[1, 0], lengths[1] = 1, 1
    return tokens, lengths


@pytest.mark.parametrize("greedy", [True, False])
@pytest.mark.parametrize("empty", ["substitute", "keep"])
def test_forced_sequences_stop_at_end_and_pad(greedy, empty):
    tokens, lengths = _run(greedy=greedy, empty=empty)
    want_t, want_l = _expected(empty)
    np.testing.assert_array_equal(tokens, want_t)
    np.testing.assert_array_equal(lengths, want_l)
    assert not np.any(tokens == END)  # END is never appended


def test_empty_policy_raise_and_validation():
    _, lengths = _run(greedy=True, empty="raise")
    assert lengths[1] == 0
    with pytest.raises(ValueError, match=r"rows \[1\]"):
        sampling.check_empty(lengths, "raise")
    sampling.check_empty(lengths, "keep")
    with pytest.raises(ValueError, match="empty must be"):
        sampling.sample(forced_step, 0, 4, max_tokens=6, end_token=END, pad_token=PAD, empty="nope")
    with pytest.raises(ValueError, match="PRNG key"):
        sampling.sample(forced_step, 0, 4, max_tokens=6, end_token=END, pad_token=PAD, greedy=False)


def test_loop_stops_when_every_row_is_done():
    calls = []
    end_at = jnp.array([3, 0, 2, 1])

    def step(state, prev, position):
        jax.debug.callback(lambda p: calls.append(int(p)), position)
        target = jnp.where(position == end_at, END, 2)
        return 50.0 * jax.nn.one_hot(target, V), state

    tokens, lengths = jax.jit(
        lambda: sampling.sample(step, 0, 4, max_tokens=20, end_token=END, pad_token=PAD)
    )()
    jax.block_until_ready(tokens)
    assert calls == [0, 1, 2, 3]  # every row is done after step 3: no call up to max_tokens = 20
    np.testing.assert_array_equal(np.asarray(lengths), [3, 1, 2, 1])  # row 1: END first -> [1]
    assert tokens.shape == (4, 20) and np.all(np.asarray(tokens)[:, 3:] == PAD)


def test_categorical_uses_fold_in_per_step_and_compiles_once():
    logits = jnp.log(jnp.array([0.1, 0.2, 0.3, 0.25, 0.15, 0.0, 0.0, 0.0]) + 1e-12)

    def step(state, prev, position):
        return jnp.broadcast_to(logits, (3, V)), state

    @chex.assert_max_traces(n=1)
    def run(key):
        return sampling.sample(
            step, 0, 3, max_tokens=5, end_token=END, pad_token=PAD, key=key, greedy=False
        )

    fn = jax.jit(run)
    key = jax.random.key(7)
    tokens, lengths = fn(key)
    want = np.stack(
        [
            np.asarray(
                jax.random.categorical(jax.random.fold_in(key, k), jnp.broadcast_to(logits, (3, V)))
            )
            for k in range(5)
        ],
        axis=1,
    )
    np.testing.assert_array_equal(np.asarray(tokens), want)
    np.testing.assert_array_equal(np.asarray(lengths), [5, 5, 5])
    other, _ = fn(jax.random.key(8))
    assert not np.array_equal(np.asarray(other), np.asarray(tokens))


CFG = gpt.GPTConfig(
    num_codes=16, embed_dim=32, clip_dim=8, block_size=9, num_layers=1, n_head=4, fc_rate=2
)


@pytest.fixture(scope="module")
def tiny():
    model = gpt.build_model(CFG)
    return model, jax.jit(lambda k: gpt.init_params(model, k))(jax.random.key(0))


def test_cached_steps_equal_the_full_forward(tiny):
    model, params = tiny
    rng = np.random.default_rng(0)
    clip = jnp.asarray(rng.normal(size=(3, 8)), jnp.float32)
    idx = jnp.asarray(rng.integers(0, 16, size=(3, 8)), jnp.int32)
    full = np.asarray(gpt.logits(params, clip, idx, model))
    cache = gpt.init_cache(model, 3)
    prev = jnp.zeros((3,), jnp.int32)
    step = jax.jit(
        lambda p, c, pos, cache: model.apply(
            {"params": params}, p, c, pos, cache, method=type(model).step
        )
    )
    for pos in range(9):
        out, cache = step(prev, clip, jnp.asarray(pos), cache)
        np.testing.assert_allclose(np.asarray(out), full[:, pos], atol=2e-5, rtol=0)
        if pos < 8:
            prev = idx[:, pos]


def test_causality_positional_table_and_dropout(tiny):
    model, params = tiny
    rng = np.random.default_rng(1)
    clip = jnp.asarray(rng.normal(size=(2, 8)), jnp.float32)
    idx = jnp.asarray(rng.integers(0, 16, size=(2, 6)), jnp.int32)
    a = np.asarray(gpt.logits(params, clip, idx, model))
    b = np.asarray(gpt.logits(params, clip, idx.at[:, 4].set((idx[:, 4] + 1) % 16), model))
    np.testing.assert_array_equal(a[:, :5], b[:, :5])  # position j sees tokens < j only
    assert np.abs(a[:, 5:] - b[:, 5:]).max() > 0
    table = gpt.sinusoid_table(9, 32)
    np.testing.assert_allclose(
        table[3, 0::2], np.sin(3 * np.exp(-np.arange(0, 32, 2) * np.log(1e4) / 32)), atol=1e-6
    )
    np.testing.assert_allclose(
        table[3, 1::2], np.cos(3 * np.exp(-np.arange(0, 32, 2) * np.log(1e4) / 32)), atol=1e-6
    )

    def train_mode(m):
        return jax.jit(lambda c, i: m.apply({"params": params}, c, i, deterministic=False,
                                            rngs={"dropout": jax.random.key(0)}))(clip, idx)

    assert np.abs(np.asarray(train_mode(model)) - a).max() > 1e-3
    model0 = gpt.build_model(dataclasses.replace(CFG, dropout=0.0))
    same = train_mode(model0)
    np.testing.assert_allclose(np.asarray(same), a, atol=1e-6)
    with pytest.raises(ValueError, match="at most block_size - 1"):
        jax.eval_shape(lambda: model.apply({"params": params}, clip, jnp.zeros((2, 9), jnp.int32)))


def test_transformer_sampler_is_batched_and_bounded(tiny):
    model, params = tiny
    clip = jnp.asarray(np.random.default_rng(2).normal(size=(5, 8)), jnp.float32)
    tokens, lengths = sampling.sample_transformer(params, clip, model=model)
    tokens, lengths = np.asarray(tokens), np.asarray(lengths)
    assert tokens.shape == (5, 8) and np.all((lengths >= 1) & (lengths <= 8))
    for t, n in zip(tokens, lengths):
        assert np.all(t[:n] < 16) and np.all(t[n:] == 17)  # codes, then PAD = K + 1
    t2, _ = sampling.sample_transformer(params, clip, jax.random.key(0), model=model, greedy=False)
    assert np.asarray(t2).shape == (5, 8)


def test_prefix_is_kept_and_continued_like_the_full_forward(tiny):
    """Continuation: each row's prefix comes back unchanged, and every later greedy pick is the
    argmax of the uncached forward over text + all tokens so far (an independent reference)."""
    from bmocap_jax.generator.inference import Generator

    model, params = tiny
    rng = np.random.default_rng(3)
    clip = jnp.asarray(rng.normal(size=(3, 8)), jnp.float32)
    prefix = rng.integers(0, 16, size=(3, 4)).astype(np.int32)
    plen = np.array([4, 2, 0], np.int32)  # row 2 has no prefix: plain sampling
    gen = Generator(model, params, CFG)
    tokens, lengths = gen.sample(clip, prefix=prefix, prefix_lengths=plen, empty="keep")
    tokens, lengths = np.asarray(tokens), np.asarray(lengths)
    plain, plain_len = gen.sample(clip[2:], empty="keep")
    np.testing.assert_array_equal(tokens[2], np.asarray(plain)[0])
    assert lengths[2] == int(np.asarray(plain_len)[0])
    for row in range(3):
        n = int(lengths[row])
        assert n >= plen[row]
        np.testing.assert_array_equal(tokens[row, : plen[row]], prefix[row, : plen[row]])
        seq = list(tokens[row, : plen[row]])
        while len(seq) < 8:
            # causal: position len(seq) sees only the tokens before it, so pad to one shape
            padded = jnp.asarray([seq + [0] * (8 - len(seq))], jnp.int32)
            logits = gpt.logits(params, clip[row : row + 1], padded, model)
            nxt = int(np.argmax(np.asarray(logits)[0, len(seq)]))
            if nxt == CFG.num_codes:
                break
            seq.append(nxt)
        np.testing.assert_array_equal(tokens[row, :n], seq)
    with pytest.raises(ValueError, match="leaves no room"):
        gen.sample(clip, prefix=np.zeros((3, 9), np.int32), prefix_lengths=np.full(3, 9))
    with pytest.raises(ValueError, match="batch"):
        gen.sample(clip, prefix=prefix[:2], prefix_lengths=plen[:2])
