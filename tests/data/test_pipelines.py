"""grain pipelines: windows, mixing proportions, determinism and resumable iterator state."""

import grain
import numpy as np
import pytest

from bmocap_jax.data import pipelines
from bmocap_jax.data.sources import FeatureClips, pad_clips
from bmocap_jax.errors import ConfigError, DataError


def make_clips(n, source, frames=(70, 130), dim=5, seed=0):
    rng = np.random.default_rng(seed)
    feats = []
    for i in range(n):
        t = int(rng.integers(*frames))
        # each row encodes (clip index, frame index) so windows can be traced back
        f = np.zeros((t, dim), np.float32)
        f[:, 0] = i
        f[:, 1] = np.arange(t)
        feats.append(f)
    return FeatureClips(feats, [f"c{i}" for i in range(n)], source)


def batches(ds, k):
    it = pipelines.iterate(ds)  # the training drivers' iterator
    return [next(it) for _ in range(k)]


def test_windows_are_contiguous_crops_of_their_clip():
    clips = make_clips(6, 0)
    ds = pipelines.training_batches(
        clips, None, batch_size=4, window=16, seed=3, mean=np.zeros(5), std=np.ones(5)
    )
    for b in batches(ds, 5):
        assert b["features"].shape == (4, 16, 5)
        for w in b["features"]:
            assert (w[:, 0] == w[0, 0]).all()
            np.testing.assert_array_equal(np.diff(w[:, 1]), 1.0)
            assert w[-1, 1] < clips.features[int(w[0, 0])].shape[0]


def test_normalisation_applied():
    clips = make_clips(3, 0)
    mean = np.array([0, 10, 0, 0, 0], np.float32)
    std = np.array([1, 2, 1, 1, 1], np.float32)
    b = batches(
        pipelines.training_batches(clips, None, batch_size=2, window=8, seed=0, mean=mean, std=std),
        1,
    )[0]
    frame = b["features"][0, 0, 1] * 2 + 10
    assert float(frame).is_integer()


def test_mixing_ratio_is_exact_and_sources_tagged():
    real, syn = make_clips(5, 0), make_clips(9, 1, seed=1)
    ds = pipelines.training_batches(real, syn, ratio=(1, 2), batch_size=6, window=8, seed=0,
                                    mean=np.zeros(5), std=np.ones(5))
    sources = np.concatenate([b["source"] for b in batches(ds, 50)])
    assert sources.sum() == 200 and len(sources) == 300  # exactly 1:2
    only_real = pipelines.training_batches(real, syn, ratio=(1, 0), batch_size=6, window=8, seed=0,
                                           mean=np.zeros(5), std=np.ones(5))
    assert not np.concatenate([b["source"] for b in batches(only_real, 5)]).any()


def test_same_seed_same_batches_different_seed_differs():
    clips = make_clips(8, 0)
    kw = dict(batch_size=4, window=8, mean=np.zeros(5), std=np.ones(5))
    a = batches(pipelines.training_batches(clips, None, seed=7, **kw), 6)
    b = batches(pipelines.training_batches(clips, None, seed=7, **kw), 6)
    c = batches(pipelines.training_batches(clips, None, seed=8, **kw), 6)
    assert all((x["features"] == y["features"]).all() for x, y in zip(a, b))
    assert any((x["features"] != y["features"]).any() for x, y in zip(a, c))


def test_batches_do_not_depend_on_read_order_or_worker_count():
    clips, syn = make_clips(8, 0), make_clips(6, 1, seed=1)
    ds = pipelines.training_batches(
        clips, syn, ratio=(1, 2), batch_size=4, window=8, seed=5, mean=np.zeros(5), std=np.ones(5)
    )
    in_order = [b["features"] for b in batches(ds, 8)]
    plain = iter(ds.to_iter_dataset(read_options=grain.ReadOptions(num_threads=0)))
    no_threads = [next(plain)["features"] for _ in range(8)]
    backwards = [ds[k]["features"] for k in reversed(range(8))][::-1]  # random access, any order
    it = iter(
        ds.to_iter_dataset().mp_prefetch(
            grain.MultiprocessingOptions(num_workers=2, per_worker_buffer_size=1)
        )
    )
    two_workers = [
        np.array(next(it)["features"]) for _ in range(8)
    ]  # copies: worker memory is released
    it.close()
    for a, b, c, d in zip(in_order, backwards, two_workers, no_threads):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
        np.testing.assert_array_equal(a, d)
    assert len({a.tobytes() for a in in_order}) == 8


def test_iterator_state_resumes_at_the_next_batch():
    clips = make_clips(8, 0)
    ds = pipelines.training_batches(
        clips, None, batch_size=4, window=8, seed=2, mean=np.zeros(5), std=np.ones(5)
    )
    it = pipelines.iterate(ds)
    for _ in range(3):
        next(it)
    state = it.get_state()
    expected = [next(it)["features"] for _ in range(2)]
    resumed = pipelines.iterate(ds)
    resumed.set_state(state)
    for e in expected:
        np.testing.assert_array_equal(next(resumed)["features"], e)


def test_the_training_iterator_reads_a_bounded_number_of_batches_ahead():
    import threading
    import time

    made = []
    lock = threading.Lock()

    def count(i):
        with lock:
            made.append(i)
        return np.full((4, 8), i, np.float32)

    it = pipelines.iterate(grain.MapDataset.range(10_000).map(count))
    assert int(next(it)[0, 0]) == 0
    time.sleep(0.5)  # the reader threads have time to run ahead
    # grain's defaults would read 500 ahead (8.6 GB at the paper's batch)
    assert len(made) <= 1 + pipelines.PREFETCH_BATCHES + pipelines.READER_THREADS
    assert [int(next(it)[0, 0]) for _ in range(20)] == list(range(1, 21))


def test_every_epoch_is_a_seeded_permutation_of_the_set():
    ds = pipelines.ShuffledEpochs(grain.MapDataset.range(7), seed=4)
    epochs = [[ds[e * 7 + k] for k in range(7)] for e in range(4)]
    assert all(sorted(e) == list(range(7)) for e in epochs)
    assert len({tuple(e) for e in epochs}) == 4  # a new order each epoch
    again = pipelines.ShuffledEpochs(grain.MapDataset.range(7), seed=4)
    assert [again[k] for k in reversed(range(28))] == [x for e in epochs for x in e][::-1]
    other = pipelines.ShuffledEpochs(grain.MapDataset.range(7), seed=5)
    assert [other[k] for k in range(7)] != epochs[0]


def test_bad_configurations():
    with pytest.raises(ConfigError):
        pipelines.parse_ratio("2")
    with pytest.raises(ConfigError):
        pipelines.parse_ratio("0:0")
    assert pipelines.parse_ratio("1:4") == (1, 4)
    with pytest.raises(ConfigError, match="no synthetic"):
        pipelines.training_batches(
            make_clips(2, 0),
            None,
            ratio=(1, 1),
            batch_size=2,
            window=8,
            seed=0,
            mean=np.zeros(5),
            std=np.ones(5),
        )
    with pytest.raises(DataError, match="shorter than the window"):
        pipelines.window_dataset(make_clips(2, 0, frames=(10, 12)), 64, 0, np.zeros(5), np.ones(5))


def test_padding_and_eval_batches():
    arrays = [np.ones((5, 2)), np.ones((9, 2))]
    padded, mask = pad_clips(arrays, multiple=4)
    assert padded.shape == (2, 12, 2) and mask.sum() == 14 and not padded[0, 5:].any()
    feats = [np.ones((t, 3), np.float32) for t in (70, 130, 42)]
    out = list(pipelines.iterate_padded(feats, batch_size=2, multiple=4, bucket=64))
    assert [o[0].shape for o in out] == [(2, 128, 3), (2, 64, 3)]
    assert out[0][1].sum() == 68 + 128  # cropped to multiples of 4
    np.testing.assert_array_equal(out[1][2], [2, -1])
