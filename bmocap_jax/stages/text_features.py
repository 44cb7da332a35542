"""The generator's text-feature cache: every distinct caption of a dataset encoded once
(`write_text_features`) into DIR/text_features.safetensors + DIR/index.json, and read back
(`load_text_features`, `TextFeatures.lookup`). Format and commands: docs/generator.md.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bmocap_jax import fileio
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.generator.text import HashedTextEncoder, TextEncoderLike

FEATURES_FILE = "text_features.safetensors"
INDEX_FILE = "index.json"
FORMAT = "bmocap-text-features"
VERSION = 1
ENCODER_KINDS = ("clip", "hashed")
HASHED_BATCH = 1024  # captions per progress step of the hashed encoder


def build_encoder(kind: str, clip_path: str | Path | None, batch_size: int = 32) -> TextEncoderLike:
    """The encoder the command asks for: CLIP from `clip_path`, or the offline hashed one."""
    from bmocap_jax.interop import clip  # torch and open_clip load only for CLIP

    if kind not in ENCODER_KINDS:
        raise ConfigError(f"--encoder must be one of {', '.join(ENCODER_KINDS)}, got {kind!r}")
    if kind == "hashed":
        if clip_path is not None:
            raise ConfigError("--clip and --encoder hashed exclude each other; give one")
        return HashedTextEncoder()
    if clip_path is None:
        raise ConfigError(clip.missing_weights_message(None))
    if batch_size < 1:
        raise ConfigError(f"--batch-size must be at least 1, got {batch_size}")
    return clip.load_clip(clip_path, batch_size=batch_size)


def dataset_captions(data_root: str | Path) -> tuple[list[str], dict[str, Any]]:
    """Distinct caption texts over the clips of ROOT/all.txt (first-seen order), and a summary.

    Clips without a caption file are counted, not fatal; a dataset with no caption is a DataError.
    """
    result = layout.load_split(data_root, "all", features=False, captions=True)
    seen: dict[str, None] = {}
    lines = 0
    for clip in result.clips:
        for caption in clip.captions:
            seen.setdefault(caption.text.strip(), None)
            lines += 1
    if not seen:
        detail = f" ({result.summary()})" if result.problems else ""
        raise DataError(f"{data_root}: no captions in the clips of all.txt{detail}")
    info = {"clips": len(result.clips), "caption_lines": lines, "skipped": len(result.problems)}
    return list(seen), info


def _encode_all(encoder: TextEncoderLike, texts: Sequence[str], progress: bool) -> np.ndarray:
    from tqdm import tqdm

    step = int(getattr(encoder, "batch_size", HASHED_BATCH))
    out = np.zeros((len(texts), encoder.dim), np.float32)
    with tqdm(
        total=len(texts),
        desc=f"text features ({encoder.kind})",
        unit="caption",
        disable=not progress,
    ) as bar:
        for start in range(0, len(texts), step):
            chunk = list(texts[start : start + step])
            try:
                out[start : start + len(chunk)] = encoder.encode(chunk)
            except DataError as exc:  # the encoder numbers captions from the batch's first
                raise DataError(f"in the batch of captions from {start}: {exc}") from exc
            bar.update(len(chunk))
    return out


def write_text_features(
    data_root: str | Path, out_dir: str | Path, encoder: TextEncoderLike, progress: bool = True
) -> dict[str, Any]:
    """Encode every distinct caption of the dataset once; write the cache; return its index."""
    texts, info = dataset_captions(data_root)
    features = _encode_all(encoder, texts, progress)
    out_dir = Path(out_dir)
    features_path = out_dir / FEATURES_FILE
    fileio.save_tensors(
        features_path,
        {"features": features},
        {"format": FORMAT, "encoder_kind": encoder.kind, "fingerprint": encoder.fingerprint},
    )
    index = {
        "format": FORMAT,
        "version": VERSION,
        "encoder": {
            "kind": encoder.kind,
            "name": encoder.name,
            "fingerprint": encoder.fingerprint,
            "dim": int(encoder.dim),
            **({"meta": encoder.meta} if getattr(encoder, "meta", None) else {}),
        },
        "dataset": str(Path(data_root).resolve()),
        "split": "all",
        **info,
        "count": len(texts),
        "features_file": FEATURES_FILE,
        "features_sha256": fileio.file_sha256(features_path),
        "captions": {t: i for i, t in enumerate(texts)},
    }
    fileio.write_json(out_dir / INDEX_FILE, index)  # written last: a cache without it is none
    return index


@dataclasses.dataclass(frozen=True)
class TextFeatures:
    """Cached features by caption text: `feats[text]` -> (dim,), `lookup(texts)` -> (N, dim)."""

    rows: dict[str, int]
    features: np.ndarray
    where: str = ""

    def __len__(self) -> int:
        return len(self.rows)

    def __contains__(self, text: object) -> bool:
        return isinstance(text, str) and text.strip() in self.rows

    def __getitem__(self, text: str) -> np.ndarray:
        return self.lookup([text])[0]

    @property
    def dim(self) -> int:
        return int(self.features.shape[1])

    def lookup(self, texts: Sequence[str]) -> np.ndarray:
        """Rows of the captions (N, dim) float32; DataError naming a caption not in the cache."""
        rows, missing = [], []
        for text in texts:
            row = self.rows.get(text.strip()) if isinstance(text, str) else None
            if row is None:
                missing.append(text)
            rows.append(row)
        if missing:
            more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
            raise DataError(
                f"{self.where}: caption {missing[0]!r}{more} is not in the text-feature cache; "
                "rebuild it for this dataset with bmocap text-features"
            )
        return self.features[np.asarray(rows, np.int64)]


def load_text_features(
    cache_dir: str | Path, fingerprint: str | None = None
) -> tuple[TextFeatures, dict[str, Any]]:
    """(TextFeatures, index meta) of a cache folder; DataError on a missing or corrupt cache, or,
    with `fingerprint`, on a cache made by another encoder."""
    cache_dir = Path(cache_dir)
    index_path = cache_dir / INDEX_FILE
    if not index_path.is_file():
        raise DataError(
            f"{index_path}: no text-feature cache here (make one: bmocap text-features)"
        )
    try:
        index = json.loads(index_path.read_text(encoding="utf-8"))
        captions = index["captions"]
        count, dim = int(index["count"]), int(index["encoder"]["dim"])
        ok = index.get("format") == FORMAT and isinstance(captions, dict)
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{index_path}: corrupt text-feature index ({exc})") from exc
    if not ok:
        raise DataError(f"{index_path}: not a {FORMAT} index")
    if int(index.get("version", 0)) > VERSION:
        raise DataError(f"{index_path}: version {index['version']} is newer than this reader")
    features_path = cache_dir / index.get("features_file", FEATURES_FILE)
    features = fileio.load_tensors(features_path, "the text-feature cache").get("features")
    if features is None or features.shape != (count, dim):
        shape = None if features is None else features.shape
        raise DataError(f"{features_path}: features {shape}, index expects ({count}, {dim})")
    if index.get("features_sha256") not in (None, fileio.file_sha256(features_path)):
        raise DataError(f"{features_path}: does not match {index_path} (written by another run?)")
    rows = sorted(captions.values()) if captions else []
    if len(captions) != count or rows != list(range(count)):
        raise DataError(f"{index_path}: caption rows are not 0..{count - 1}")
    if fingerprint is not None and index["encoder"].get("fingerprint") != fingerprint:
        raise DataError(
            f"{index_path}: made by encoder {index['encoder'].get('name')!r} (fingerprint "
            f"{str(index['encoder'].get('fingerprint'))[:12]}), not the one expected "
            f"({fingerprint[:12]}); rebuild it with bmocap text-features"
        )
    meta = {k: v for k, v in index.items() if k != "captions"}
    return TextFeatures(dict(captions), np.asarray(features, np.float32), str(cache_dir)), meta
