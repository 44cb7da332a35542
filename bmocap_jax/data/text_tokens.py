"""The text-token dataset: the token folder `bmocap tokenize` writes (`tokens.json` + ID.npy),
its training items and the generator's batch pipeline, with T2M-GPT's item and sampling rules
(docs/generator.md#the-text-token-dataset)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import grain
import numpy as np

from bmocap_jax.data.pipelines import ShuffledEpochs, process_batches
from bmocap_jax.data.text_motion import FPS
from bmocap_jax.errors import ConfigError, DataError

INDEX_FILE = "tokens.json"
FORMAT = "bmocap-text-tokens"
VERSION = 1
BLOCK_SIZE = 51  # T2M-GPT's block size: the text slot + at most 50 tokens (with END)
MIN_FRAMES = 40  # T2M-GPT's dataset_tokenize: clips with 40 <= frames < 200
MAX_FRAMES = 200  # exclusive
SHOW = 5  # how many names an error message lists


def tokenizer_fingerprint(
    model_config: Mapping[str, Any], quantizer_config: Mapping[str, Any], codewords: np.ndarray
) -> str:
    """sha256 over the canonical JSON of the model and quantizer configs and a digest of the
    codebook (dtype, shape and bytes): equal configs with other weights give other hashes."""
    canonical = json.dumps(
        {"model": dict(model_config), "quantizer": dict(quantizer_config)},
        sort_keys=True,
        separators=(",", ":"),
    )
    book = np.ascontiguousarray(np.asarray(codewords))
    book_digest = hashlib.sha256(
        f"{book.dtype.str}{book.shape}".encode() + book.tobytes()
    ).hexdigest()
    return hashlib.sha256(f"{canonical}\n{book_digest}".encode()).hexdigest()


# --------------------------------------------------------------------------------------------
# The folder


def _clip_caption(entry: Any, where: str) -> dict:
    if not isinstance(entry, dict) or not isinstance(entry.get("text"), str):
        raise DataError(f"{where}: a caption must be an object with a 'text' string")
    try:
        start, end = float(entry.get("start", 0.0)), float(entry.get("end", 0.0))
    except (TypeError, ValueError) as exc:
        raise DataError(f"{where}: caption {entry['text']!r}: start/end must be numbers") from exc
    return {**entry, "start": start, "end": end}


def read_token_index(folder: str | Path) -> dict:
    """The index of a token folder with every clip's codes loaded and checked.

    Returns the JSON index plus ``folder`` (str) and, in each clip entry, ``codes`` (int32 (L,)).
    DataError on: no tokens.json, unreadable JSON, another format or a newer version, missing
    fields, a listed clip file missing or unreadable, codes not int32 of shape (num_tokens,), or
    codes outside [0, num_codes).
    """
    folder = Path(folder)
    path = folder / INDEX_FILE
    if not path.is_file():
        raise DataError(
            f"{path}: no token index here (make one: bmocap tokenize --workdir TOKENIZER "
            "--data DATASET --out DIR)"
        )
    try:
        index = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: unreadable token index ({exc})") from exc
    if not isinstance(index, dict) or index.get("format") != FORMAT:
        found = index.get("format") if isinstance(index, dict) else type(index).__name__
        raise DataError(f"{path}: not a {FORMAT} index (format {found!r})")
    version = index.get("version")
    if not isinstance(version, int) or version > VERSION:
        raise DataError(f"{path}: version {version!r}, this reader knows versions <= {VERSION}")
    for key, kind in (("num_codes", int), ("downsampling", int), ("clips", list),
                      ("tokenizer_hash", str)):
        if not isinstance(index.get(key), kind) or isinstance(index.get(key), bool):
            raise DataError(f"{path}: field {key!r} missing or not a {kind.__name__}")
    num_codes, unit = index["num_codes"], index["downsampling"]
    if num_codes < 1 or unit < 1:
        raise DataError(f"{path}: num_codes and downsampling must be positive, "
                        f"got {num_codes} and {unit}")
    clips, seen = [], set()
    for k, clip in enumerate(index["clips"]):
        where = f"{path}, clip {k}"
        if not isinstance(clip, dict) or not isinstance(clip.get("id"), str):
            raise DataError(f"{where}: a clip entry must be an object with an 'id' string")
        clip_id = clip["id"]
        where = f"{path}, clip {clip_id!r}"
        if clip_id in seen:
            raise DataError(f"{where}: listed twice")
        seen.add(clip_id)
        n = clip.get("num_tokens")
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise DataError(f"{where}: 'num_tokens' missing or not a non-negative integer")
        captions = clip.get("captions", [])
        if not isinstance(captions, list):
            raise DataError(f"{where}: 'captions' must be a list")
        file = folder / f"{clip_id}.npy"
        if not file.is_file():
            raise DataError(f"{file}: token file of clip {clip_id!r} listed in {path} is missing")
        try:
            codes = np.load(file, allow_pickle=False)
        except Exception as exc:  # noqa: BLE001 - any reader failure is a data problem
            raise DataError(f"{file}: unreadable ({type(exc).__name__}: {exc})") from exc
        if codes.dtype != np.int32 or codes.shape != (n,):
            raise DataError(
                f"{file}: codes {codes.dtype} {codes.shape}, {path} expects int32 ({n},)"
            )
        if n and (codes.min() < 0 or codes.max() >= num_codes):
            raise DataError(
                f"{file}: codes must lie in [0, {num_codes}) (num_codes of {path}), "
                f"got [{codes.min()}, {codes.max()}]"
            )
        caps = [_clip_caption(c, where) for c in captions]
        clips.append({**clip, "captions": caps, "codes": codes})
    return {**index, "clips": clips, "folder": str(folder)}


def check_tokenizer(index: Mapping, tokenizer_hash: str | None, num_codes: int) -> None:
    """DataError when the token folder was made by another tokenizer (hash; skipped when None)
    or with another codebook size K; the message names both."""
    where = index.get("folder", "the token folder")
    if int(index["num_codes"]) != int(num_codes):
        raise DataError(
            f"{where}: tokens of a tokenizer with K = {index['num_codes']} codes, expected "
            f"K = {num_codes}; re-tokenise with this tokenizer (bmocap tokenize)"
        )
    if tokenizer_hash is not None and index.get("tokenizer_hash") != tokenizer_hash:
        raise DataError(
            f"{where}: made by tokenizer {str(index.get('tokenizer_hash'))[:12]}, not by this "
            f"one ({tokenizer_hash[:12]}); re-tokenise with this tokenizer (bmocap tokenize)"
        )


# --------------------------------------------------------------------------------------------
# Items


@dataclasses.dataclass(frozen=True, eq=False)  # eq=False: it holds an array
class TokenItem:
    """One training item: tokens[start:stop] of clip `clip_id` and the captions to draw from."""

    name: str
    clip_id: str
    start: int
    stop: int
    tokens: np.ndarray  # int32 (stop - start,)
    captions: tuple[str, ...]

    @property
    def num_tokens(self) -> int:
        return int(self.tokens.shape[0])


def timed_slice(start_s: float, end_s: float, unit: int, fps: int = FPS) -> tuple[int, int]:
    """Token indices of a caption's [start_s, end_s]: T2M-GPT's int(t * fps / unit) (so the float
    rounding is the same), negative starts clamped to 0."""
    return max(int(start_s * fps / unit), 0), int(end_s * fps / unit)


def build_items_report(index: Mapping) -> tuple[list[TokenItem], dict[str, Any]]:
    """(items, counts) under T2M-GPT's item rules (module docstring); counts: `items`,
    `whole_clip_items`, `timed_items`, `empty_timed_slices` (timed captions skipped, their slice
    is empty), `clips_without_caption` (clips that gave no item) and their first `skipped_ids`."""
    unit = int(index["downsampling"])
    items: list[TokenItem] = []
    whole = timed = empty = 0
    skipped: list[str] = []
    for clip in index["clips"]:
        codes = np.asarray(clip["codes"], np.int32)
        n = codes.shape[0]
        untimed, own = [], []
        for k, cap in enumerate(clip.get("captions", [])):
            text = cap["text"]
            if float(cap.get("start", 0.0)) == 0.0 and float(cap.get("end", 0.0)) == 0.0:
                untimed.append(text)
                continue
            lo, hi = timed_slice(float(cap["start"]), float(cap["end"]), unit)
            hi = min(hi, n)
            if lo >= hi:
                empty += 1
                continue
            own.append(TokenItem(f"{clip['id']}@{k}", clip["id"], lo, hi, codes[lo:hi], (text,)))
        if untimed and n > 0:
            items.append(TokenItem(clip["id"], clip["id"], 0, n, codes, tuple(untimed)))
            whole += 1
        items.extend(own)
        timed += len(own)
        if not untimed and not own:
            skipped.append(clip["id"])
    report = {
        "items": len(items),
        "whole_clip_items": whole,
        "timed_items": timed,
        "empty_timed_slices": empty,
        "clips_without_caption": len(skipped),
        "skipped_ids": skipped[:SHOW],
    }
    return items, report


def build_items(index: Mapping) -> list[TokenItem]:
    """The training items of a token index (`read_token_index`); counts: `build_items_report`."""
    return build_items_report(index)[0]


def count_truncated(items: Sequence[TokenItem], block_size: int = BLOCK_SIZE) -> int:
    """How many items have more than block_size - 1 tokens (a sample of them is cut)."""
    return sum(1 for it in items if it.num_tokens > block_size - 1)


# --------------------------------------------------------------------------------------------
# The pipeline


def _has(text_features: Any, text: str) -> bool:
    if hasattr(type(text_features), "__contains__"):
        return text in text_features
    try:  # only `[text]`: try it
        text_features[text]
    except (KeyError, DataError):
        return False
    return True


def resolve_text_features(
    items: Sequence[TokenItem], text_features: Any
) -> tuple[list[np.ndarray], int]:
    """Per item its captions' features (C_i, D) float32, and D; DataError listing the first few
    captions without a feature (all are checked before any training starts)."""
    distinct = list(dict.fromkeys(c for it in items for c in it.captions))
    missing = [c for c in distinct if not _has(text_features, c)]
    if missing:
        shown = ", ".join(repr(c) for c in missing[:SHOW])
        more = f" and {len(missing) - SHOW} more" if len(missing) > SHOW else ""
        raise DataError(
            f"{len(missing)} of {len(distinct)} captions have no text feature: {shown}{more}; "
            "build the text-feature cache for this dataset (bmocap text-features)"
        )
    if hasattr(text_features, "lookup"):
        table = np.asarray(text_features.lookup(distinct), np.float32)
    else:
        table = np.stack([np.asarray(text_features[c], np.float32) for c in distinct])
    if table.ndim != 2 or table.shape[0] != len(distinct):
        raise DataError(f"text features must be one vector per caption, got shape {table.shape}")
    row = {c: i for i, c in enumerate(distinct)}
    return [table[[row[c] for c in it.captions]] for it in items], int(table.shape[1])


@dataclasses.dataclass
class TextTokenSource:
    """Random-access source: element i -> {'tokens': (L_i,) int32, 'text_features': (C_i, D)}."""

    tokens: list[np.ndarray]
    text_features: list[np.ndarray]

    def __len__(self) -> int:
        return len(self.tokens)

    def __getitem__(self, index: int) -> dict:
        return {"tokens": self.tokens[index], "text_features": self.text_features[index]}


@dataclasses.dataclass(frozen=True)
class SampleTextTokens:
    """grain random_map: a random caption's feature, the drop rule, END and PAD (module
    docstring) -> {'text_feature': (D,) float32, 'tokens': (block_size,) int32, 'length': int32
    (tokens before END)}."""

    block_size: int
    num_codes: int

    def __call__(self, element: dict, rng: np.random.Generator) -> dict:
        feats = element["text_features"]
        row = int(rng.integers(feats.shape[0]))
        coin = int(rng.integers(3)) == 2  # choice([False, False, True])
        coin2 = int(rng.integers(2)) == 0  # choice([True, False]): True drops the last token
        tokens = element["tokens"]
        if coin and tokens.shape[0] >= 2:
            tokens = tokens[:-1] if coin2 else tokens[1:]
        tokens = tokens[: self.block_size - 1]
        n = tokens.shape[0]
        out = np.full((self.block_size,), self.num_codes + 1, np.int32)  # PAD = K + 1
        out[:n] = tokens
        out[n] = self.num_codes  # END = K
        return {
            "text_feature": np.asarray(feats[row], np.float32),
            "tokens": out,
            "length": np.int32(n),
        }


def text_token_batches(
    items: Sequence[TokenItem],
    text_features: Any,
    *,
    batch_size: int,
    block_size: int = BLOCK_SIZE,
    num_codes: int,
    seed: int,
    process: tuple[int, int] = (0, 1),
) -> grain.MapDataset:
    """Infinite, reshuffled-per-epoch batches {'text_feature': (B, D) float32, 'tokens':
    (B, block_size) int32, 'length': (B,) int32}: source -> seed -> shuffle -> repeat ->
    random_map(SampleTextTokens) -> batch(drop_remainder=True).

    `text_features`: caption -> (D,) vector, a Mapping or an object with `[text]` (and
    optionally `lookup(texts)`), e.g. `stages.text_features.TextFeatures`. Every caption is
    resolved here (DataError naming the missing ones). Randomness comes only from grain's
    per-element generator, so batch k is the same for any worker count and a saved iterator
    state resumes exactly. `process`: (index, count), this process's rows of every batch
    (`pipelines.process_batches`).
    """
    if batch_size < 1:
        raise ConfigError(f"batch_size must be at least 1, got {batch_size}")
    if block_size < 2:
        raise ConfigError(f"block_size must be at least 2 (one token and END), got {block_size}")
    if not items:
        raise DataError("no text-token item to train on (no clip with a usable caption)")
    empty = [it.name for it in items if it.num_tokens == 0]
    if empty:
        raise DataError(f"items without tokens: {', '.join(empty[:SHOW])}")
    bad = [it.name for it in items if it.tokens.min() < 0 or it.tokens.max() >= num_codes]
    if bad:
        raise DataError(f"items with codes outside [0, {num_codes}): {', '.join(bad[:SHOW])}")
    feats, _ = resolve_text_features(items, text_features)
    source = TextTokenSource([np.asarray(it.tokens, np.int32) for it in items], feats)
    samples = (
        ShuffledEpochs(grain.MapDataset.source(source).seed(seed), seed)
        .random_map(SampleTextTokens(block_size, num_codes))
    )
    return process_batches(samples, batch_size, process)
