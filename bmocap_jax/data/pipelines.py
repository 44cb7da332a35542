"""grain pipelines: random training windows (optionally a real:synthetic mixture) and padded
whole-clip batches for evaluation.

The window pipeline is: source -> seed -> shuffled epochs -> random window -> normalise, per
source; sources are mixed by an exact proportional interleave (`MapDataset.mix`), then batched
with `drop_remainder` so every batch has a static shape. Its iterator state is a small dict
(checkpointed with the model), so a resumed run continues with the very next batch.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Iterator, Sequence

import grain
import numpy as np

from bmocap_jax.data.humanml3d import LoadResult
from bmocap_jax.data.sources import (
    FeatureClips,
    Normalize,
    RandomPaddedWindow,
    RandomWindow,
    bucket_length,
    pad_clips,
)
from bmocap_jax.errors import ConfigError, DataError


def parse_ratio(text: str) -> tuple[int, int]:
    """'1:2' -> (1, 2): one real window per two synthetic on average; '1:0' is real only."""
    try:
        real, syn = (int(part) for part in text.split(":"))
    except ValueError as exc:
        raise ConfigError(f"ratio must look like REAL:SYNTHETIC, e.g. 1:2, got {text!r}") from exc
    if real < 0 or syn < 0 or real + syn == 0:
        raise ConfigError(f"ratio parts must be non-negative and not both zero, got {text!r}")
    return real, syn


def clip_report(loaded: LoadResult, root, split: str, *, strict: bool = False) -> dict:
    """What a split gave a training or synthesis run: {'root', 'split', 'listed', 'used',
    'skipped': [{'id', 'reason'}], 'summary'}, for its run record. Skipped clips are never
    silent: with `strict` any skipped clip is a DataError naming the first few and why."""
    skipped = [{"id": p.id, "reason": p.reason} for p in loaded.problems]
    where = f"{root} [{split}]"
    if strict and skipped:
        first = "; ".join(f"{s['id']}: {s['reason']}" for s in skipped[:3])
        more = f" (and {len(skipped) - 3} more)" if len(skipped) > 3 else ""
        raise DataError(
            f"{where}: --strict: {len(skipped)} of {len(skipped) + len(loaded.clips)} listed "
            f"clips cannot be used: {first}{more}"
        )
    return {
        "root": str(root),
        "split": split,
        "listed": len(loaded.clips) + len(skipped),
        "used": len(loaded.clips),
        "skipped": skipped,
        "summary": loaded.summary(),
    }


def skip_message(report: dict, record: str) -> str | None:
    """The one line a command prints when `clip_report` skipped clips (None when it did not)."""
    if not report["skipped"]:
        return None
    return (
        f"{report['root']} [{report['split']}]: skipped {len(report['skipped'])} of "
        f"{report['listed']} listed clips ({report['summary']}); the list is in {record} "
        "(--strict refuses such data)"
    )


def report_skipped(loaded: LoadResult, root, split: str, record: str) -> dict:
    """`clip_report` of an evaluation's split, with its one line on stderr when clips were
    skipped (evaluations never refuse: they say what they left out and where it is listed)."""
    import sys

    report = clip_report(loaded, root, split)
    message = skip_message(report, record)
    if message:
        print(message.replace(" (--strict refuses such data)", ""), file=sys.stderr)
    return report


# Batches a training iterator reads ahead, and its reader threads. grain's defaults (16 threads,
# 500 elements) read 500 batches ahead: measured on a 14-clip set, 7 s of CPU spent while a
# 12-step run compiled, and at the paper's batch (256 x 64 x 263 float32) 8.6 GB of memory.
PREFETCH_BATCHES = 8
READER_THREADS = 2


def iterate(ds: grain.MapDataset) -> grain.DatasetIterator:
    """A checkpointable iterator over batches `ds`, reading PREFETCH_BATCHES ahead on
    READER_THREADS threads (the order, and so every batch, does not depend on them)."""
    options = grain.ReadOptions(num_threads=READER_THREADS, prefetch_buffer_size=PREFETCH_BATCHES)
    return iter(ds.to_iter_dataset(read_options=options))


def process_batches(
    elements: grain.MapDataset, batch_size: int, process: tuple[int, int] = (0, 1)
) -> grain.MapDataset:
    """Batches of `batch_size` consecutive elements (the last partial one dropped), of which
    process i of n reads rows i*b .. (i+1)*b - 1 (b = batch_size / n) and computes no other:
    the global batch k is the same for any process count, and so is the iterator state."""
    index, count = process
    if batch_size % count:
        raise ConfigError(f"data.batch_size {batch_size} is not divisible by {count} processes")
    if count == 1:
        return elements.batch(batch_size, drop_remainder=True)
    return elements.batch(batch_size // count, drop_remainder=True).slice(slice(index, None, count))


@functools.lru_cache(maxsize=16)
def epoch_order(seed: int, epoch: int, size: int) -> np.ndarray:
    """The order of epoch `epoch` of a `size`-element set: a seeded numpy permutation."""
    return np.random.default_rng((seed, epoch)).permutation(size)


class ShuffledEpochs(grain.MapDataset):
    """The parent's elements repeated without end, each epoch in its own seeded order.

    Instead of grain's `.shuffle().repeat()`: its per-element `index_shuffle` costs more the
    smaller the set (3.5 ms per element at 14 clips, 0.14 ms at 280, 10 us at 23,000; measured
    on a 2-core AMD EPYC), while one permutation per epoch costs microseconds."""

    def __init__(self, parent: grain.MapDataset, seed: int):
        super().__init__(parent)
        self._seed = int(seed)

    def __len__(self) -> int:
        return sys.maxsize

    def __getitem__(self, index):
        if isinstance(index, slice):
            return self.slice(index)
        size = len(self._parent)
        epoch, position = divmod(int(index), size)
        return self._parent[int(epoch_order(self._seed, epoch, size)[position])]

    def __str__(self) -> str:
        return f"ShuffledEpochs(seed={self._seed})"


def window_dataset(
    clips: FeatureClips, window: int, seed: int, mean: np.ndarray, std: np.ndarray
) -> grain.MapDataset:
    """Infinite, reshuffled-per-epoch stream of normalised random windows from one source."""
    if len(clips) == 0:
        raise DataError(f"no clip has the {window} frames a training window needs")
    short = [i for i, f in zip(clips.ids, clips.features) if f.shape[0] < window]
    if short:
        raise DataError(f"clips shorter than the window ({window} frames): {', '.join(short[:5])}")
    return (
        ShuffledEpochs(grain.MapDataset.source(clips).seed(seed), seed)
        .random_map(RandomWindow(window))
        .map(Normalize(np.asarray(mean, np.float32), np.asarray(std, np.float32)))
    )


def _strip(element: dict) -> dict:
    return {"features": element["features"], "source": element["source"]}


def training_batches(
    real: FeatureClips,
    synthetic: FeatureClips | None,
    *,
    ratio: tuple[int, int] = (1, 0),
    batch_size: int,
    window: int,
    seed: int,
    mean: np.ndarray,
    std: np.ndarray,
    process: tuple[int, int] = (0, 1),
) -> grain.MapDataset:
    """Batches {'features': (B, window, D), 'source': (B,)} mixing real and synthetic by ratio
    (this process's rows of them: `process_batches`)."""
    real_weight, syn_weight = ratio
    parts, weights = [], []
    if real_weight > 0:
        parts.append(window_dataset(real, window, seed, mean, std).map(_strip))
        weights.append(real_weight)
    if syn_weight > 0:
        if synthetic is None or len(synthetic) == 0:
            raise ConfigError(
                f"ratio {real_weight}:{syn_weight} asks for synthetic windows "
                "but no synthetic data was given"
            )
        parts.append(window_dataset(synthetic, window, seed + 1, mean, std).map(_strip))
        weights.append(syn_weight)
    mixed = parts[0] if len(parts) == 1 else grain.MapDataset.mix(parts, weights=weights)
    return process_batches(mixed, batch_size, process)


def iterate_padded(
    features: Sequence[np.ndarray], batch_size: int, multiple: int = 4, bucket: int = 64
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Yield (padded (B, T, D), mask (B, T), indices (B,)) over clips in order.

    Each clip is cropped to a multiple of `multiple` frames (the tokenizer's downsampling) and
    padded to a bucketed length; the last batch is padded with empty rows (mask all False,
    index -1) so every batch has the same batch size.
    """
    order = list(range(len(features)))
    for start in range(0, len(order), batch_size):
        idx = order[start : start + batch_size]
        cropped = [features[i][: (features[i].shape[0] // multiple) * multiple] for i in idx]
        if any(c.shape[0] == 0 for c in cropped):
            raise DataError(f"a clip is shorter than {multiple} frames")
        length = bucket_length(max(c.shape[0] for c in cropped), bucket)
        padded, mask = pad_clips(cropped, length=length)
        indices = np.array(idx, np.int32)
        if len(idx) < batch_size:
            extra = batch_size - len(idx)
            padded = np.concatenate([padded, np.zeros((extra,) + padded.shape[1:], np.float32)])
            mask = np.concatenate([mask, np.zeros((extra, mask.shape[1]), bool)])
            indices = np.concatenate([indices, np.full((extra,), -1, np.int32)])
        yield padded, mask, indices


def padded_window_batches(
    clips: FeatureClips,
    *,
    min_window: int,
    max_window: int,
    batch_size: int,
    seed: int,
    start_probability: float = 0.0,
    process: tuple[int, int] = (0, 1),
) -> grain.MapDataset:
    """Infinite, reshuffled-per-epoch batches {'features': (B, max_window, 263),
    'mask': (B, max_window)} (this process's rows of them: `process_batches`)."""
    if not 2 <= min_window <= max_window:
        raise ConfigError(
            "data windows must satisfy 2 <= min_window <= max_window, "
            f"got {min_window}..{max_window}"
        )
    windows = (
        ShuffledEpochs(grain.MapDataset.source(clips).seed(seed), seed)
        .random_map(RandomPaddedWindow(min_window, max_window, start_probability))
    )
    return process_batches(windows, batch_size, process)
