"""The text side of the text-motion evaluator (caption tokens, vocabularies, GloVe) and the
evaluation items and seeded source of the HumanML3D protocol
(docs/evaluation.md#text-inputs-and-evaluation-items-datatext_motionpy)."""

from __future__ import annotations

import collections
import dataclasses
import pickle
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data.humanml3d import Caption, Clip
from bmocap_jax.errors import DataError

POS_CLASSES: tuple[str, ...] = (
    "VERB", "NOUN", "DET", "ADP", "NUM", "AUX", "PRON", "ADJ", "ADV",
    "Loc_VIP", "Body_VIP", "Obj_VIP", "Act_VIP", "Desc_VIP", "OTHER",
)
POS_INDEX: dict[str, int] = {name: i for i, name in enumerate(POS_CLASSES)}
OTHER = POS_INDEX["OTHER"]

# Words whose class overrides their spaCy POS; looked up in this order (first list wins).
VIP_WORDS: dict[str, tuple[str, ...]] = {
    "Loc_VIP": (
        "left",
        "right",
        "clockwise",
        "counterclockwise",
        "anticlockwise",
        "forward",
        "back",
        "backward",
        "up",
        "down",
        "straight",
        "curve",
    ),
    "Body_VIP": (
        "arm",
        "chin",
        "foot",
        "feet",
        "face",
        "hand",
        "mouth",
        "leg",
        "waist",
        "eye",
        "knee",
        "shoulder",
        "thigh",
    ),
    "Obj_VIP": (
        "stair",
        "dumbbell",
        "chair",
        "window",
        "floor",
        "car",
        "ball",
        "handrail",
        "baseball",
        "basketball",
    ),
    "Act_VIP": (
        "walk",
        "run",
        "swing",
        "pick",
        "bring",
        "kick",
        "put",
        "squat",
        "throw",
        "hop",
        "dance",
        "jump",
        "turn",
        "stumble",
        "stop",
        "sit",
        "lift",
        "lower",
        "raise",
        "wash",
        "stand",
        "kneel",
        "stroll",
        "rub",
        "bend",
        "balance",
        "flap",
        "jog",
        "shuffle",
        "lean",
        "rotate",
        "spin",
        "spread",
        "climb",
    ),
    "Desc_VIP": (
        "slowly",
        "carefully",
        "fast",
        "careful",
        "slow",
        "quickly",
        "happy",
        "angry",
        "sad",
        "happily",
        "angrily",
        "sadly",
    ),
}
SOS, EOS, UNK = "sos", "eos", "unk"
SPECIAL_WORDS = (SOS, EOS, UNK)
MAX_TEXT_LEN = 20
GLOVE_FILES = ("our_vab_data.npy", "our_vab_words.pkl", "our_vab_idx.pkl")

MIN_MOTION_LEN = 40
MAX_MOTION_LEN = 200  # exclusive
MAX_MOTION_LENGTH = 196  # padded length
UNIT_LENGTH = 4
FPS = 20


# --------------------------------------------------------------------------------------------
# Vocabulary and tokens


@dataclasses.dataclass(frozen=True)
class Vocabulary:
    """Ordered words; row k of a word-vector table belongs to words[k]."""

    words: tuple[str, ...]
    _index: dict = dataclasses.field(default=None, repr=False, compare=False, hash=False)  # type: ignore[assignment]

    def __post_init__(self):
        index = {w: i for i, w in enumerate(self.words)}
        if len(index) != len(self.words):
            dup = [w for w, c in collections.Counter(self.words).items() if c > 1]
            raise DataError(f"vocabulary has duplicate words: {dup[:10]}")
        missing = [w for w in SPECIAL_WORDS if w not in index]
        if missing:
            raise DataError(f"vocabulary lacks the special words {missing} (needs sos, eos, unk)")
        object.__setattr__(self, "_index", index)

    def __len__(self) -> int:
        return len(self.words)

    def __contains__(self, word: str) -> bool:
        return word in self._index

    def id(self, word: str) -> int | None:
        return self._index.get(word)


def vip_class(word: str) -> str | None:
    for name, words in VIP_WORDS.items():
        if word in words:
            return name
    return None


def split_token(token: str) -> tuple[str, str]:
    """'word/POS' -> (word, POS); a token without '/' has POS OTHER."""
    word, sep, pos = token.rpartition("/")
    return (word, pos) if sep else (token, "OTHER")


def token_ids(token: str, vocab: Vocabulary) -> tuple[int, int]:
    """(word id, POS class id) of one 'word/POS' token, with the VIP and unknown-word rules."""
    word, pos = split_token(token)
    wid = vocab.id(word)
    if wid is None:
        return vocab.id(UNK), OTHER
    return wid, POS_INDEX.get(vip_class(word) or pos, OTHER)


def caption_tokens(caption: Caption) -> tuple[str, ...]:
    """The caption's tokens; captions without tokens fall back to its lower-case words
    (POS OTHER)."""
    if caption.tokens:
        return tuple(caption.tokens)
    return tuple(f"{w}/OTHER" for w in re.findall(r"[a-z]+", caption.text.lower()))


def wrap_tokens(tokens: Sequence[str], max_text_len: int = MAX_TEXT_LEN) -> tuple[list[str], int]:
    """Crop to max_text_len, add sos/eos, pad with unk to max_text_len + 2; returns
    (tokens, sent_len)."""
    body = list(tokens[:max_text_len])
    wrapped = [f"{SOS}/OTHER"] + body + [f"{EOS}/OTHER"]
    sent_len = len(wrapped)
    return wrapped + [f"{UNK}/OTHER"] * (max_text_len + 2 - sent_len), sent_len


def encode_tokens(
    tokens: Sequence[str], vocab: Vocabulary, max_text_len: int = MAX_TEXT_LEN
) -> tuple[np.ndarray, np.ndarray, int]:
    """Tokens -> (word ids (L+2,), POS ids (L+2,), sent_len)."""
    wrapped, sent_len = wrap_tokens(tokens, max_text_len)
    ids = np.array([token_ids(t, vocab) for t in wrapped], np.int32)
    return ids[:, 0], ids[:, 1], sent_len


def encode_captions(
    captions: Sequence[Caption], vocab: Vocabulary, max_text_len: int = MAX_TEXT_LEN
):
    """Captions -> word ids (N, L+2), POS ids (N, L+2), sent_len (N,)."""
    out = [encode_tokens(caption_tokens(c), vocab, max_text_len) for c in captions]
    if not out:
        width = max_text_len + 2
        return (
            np.zeros((0, width), np.int32),
            np.zeros((0, width), np.int32),
            np.zeros((0,), np.int32),
        )
    return (np.stack([o[0] for o in out]), np.stack([o[1] for o in out]),
            np.array([o[2] for o in out], np.int32))


def text_inputs(word_ids, pos_ids, word_vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ids -> the evaluator's inputs: word vectors (..., L, dim_word) and POS one-hot
    (..., L, 15)."""
    word_vecs = np.asarray(word_vectors, np.float32)[np.asarray(word_ids)]
    pos_onehot = np.eye(len(POS_CLASSES), dtype=np.float32)[np.asarray(pos_ids)]
    return word_vecs, pos_onehot


def build_vocabulary(captions: Iterable[Caption], min_count: int = 1) -> Vocabulary:
    """sos, eos, unk, then every word seen at least `min_count` times in the captions (sorted)."""
    counts = collections.Counter(split_token(t)[0] for c in captions for t in caption_tokens(c))
    words = sorted(w for w, n in counts.items() if n >= min_count and w not in SPECIAL_WORDS)
    return Vocabulary(SPECIAL_WORDS + tuple(words))


class _PlainUnpickler(pickle.Unpickler):
    """Unpickles only builtin containers and strings (the GloVe files hold a list and a dict)."""

    def find_class(self, module, name):
        raise pickle.UnpicklingError(f"refusing to load {module}.{name} from a vocabulary file")


def _read_pickle(path: Path):
    try:
        with open(path, "rb") as f:
            return _PlainUnpickler(f).load()
    except Exception as exc:  # noqa: BLE001
        raise DataError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from exc


def load_glove(glove_dir: str | Path, prefix: str = "our_vab") -> tuple[Vocabulary, np.ndarray]:
    """The official evaluator's GloVe subset: (vocabulary, vectors (V, 300) float32).

    Reads GLOVE_DIR/{prefix}_data.npy, {prefix}_words.pkl (word list) and {prefix}_idx.pkl
    (word -> row). Never downloads: these files come with the T2M evaluator download.
    """
    glove_dir = Path(glove_dir)
    names = [f"{prefix}_data.npy", f"{prefix}_words.pkl", f"{prefix}_idx.pkl"]
    missing = [n for n in names if not (glove_dir / n).is_file()]
    if missing:
        raise DataError(
            f"GloVe folder {glove_dir}: missing {', '.join(missing)}. "
            "These files ship with the T2M "
            "evaluator download (folder glove/ of EricGuo5513/text-to-motion or T2M-GPT's "
            "prepare/download_glove.sh); they are never downloaded automatically. Without them, "
            "train an evaluator with a learned vocabulary (--set text=vocab)."
        )
    try:
        vectors = np.load(glove_dir / names[0], allow_pickle=False)
    except Exception as exc:  # noqa: BLE001
        raise DataError(
            f"{glove_dir / names[0]}: unreadable ({type(exc).__name__}: {exc})"
        ) from exc
    words = _read_pickle(glove_dir / names[1])
    word2idx = _read_pickle(glove_dir / names[2])
    if vectors.ndim != 2 or not isinstance(words, (list, tuple)) or not isinstance(word2idx, dict):
        raise DataError(
            f"GloVe folder {glove_dir}: expected (V, D) vectors, a word list and a word->index dict"
        )
    rows = []
    for w in words:
        k = word2idx.get(w)
        if k is None or not 0 <= int(k) < vectors.shape[0]:
            raise DataError(f"GloVe folder {glove_dir}: word {w!r} has no valid row in {names[2]}")
        rows.append(int(k))
    return Vocabulary(tuple(str(w) for w in words)), np.asarray(vectors[rows], np.float32)


# --------------------------------------------------------------------------------------------
# Evaluation items


@dataclasses.dataclass(frozen=True)
class EvalItem:
    """One text-motion item: feature rows [start, stop) of clip `clip_id` and its captions."""

    name: str
    clip_id: str
    start: int
    stop: int
    captions: tuple[Caption, ...]

    @property
    def num_frames(self) -> int:
        return self.stop - self.start


def build_eval_items(
    clips: Sequence[Clip],
    min_len: int = MIN_MOTION_LEN,
    max_len: int = MAX_MOTION_LEN,
    fps: int = FPS,
) -> list[EvalItem]:
    """Items of the evaluation protocol from loaded clips (features and captions)."""
    items = []
    for clip in clips:
        n = clip.num_frames
        if not min_len <= n < max_len:
            continue
        whole = tuple(c for c in clip.captions if c.start == 0.0 and c.end == 0.0)
        if whole:
            items.append(EvalItem(clip.id, clip.id, 0, n, whole))
        for k, c in enumerate(clip.captions):
            if c.start == 0.0 and c.end == 0.0:
                continue
            start, stop = max(int(c.start * fps), 0), min(int(c.end * fps), n)
            if min_len <= stop - start < max_len:
                items.append(EvalItem(f"{clip.id}@{k}", clip.id, start, stop, (c,)))
    return items


def round_length(n: int, coin: float, unit: int = UNIT_LENGTH) -> int:
    """The protocol's length: floor(n/unit)*unit when coin >= 1/3 (probability 2/3), else one
    unit less."""
    units = n // unit if coin >= 1.0 / 3.0 else n // unit - 1
    return max(units, 0) * unit


def crop_window(n: int, coin: float, offset_u: float, unit: int = UNIT_LENGTH) -> tuple[int, int]:
    """(offset, length) of the random crop from two uniforms in [0, 1)."""
    m = round_length(n, coin, unit)
    offset = min(int(offset_u * (n - m + 1)), n - m)
    return offset, m


def item_rng(seed: int, repeat: int, index: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(repeat), int(index)])


def normalize_pad(
    x: np.ndarray, mean: np.ndarray | None, std: np.ndarray | None, length: int
) -> np.ndarray:
    """(t, D) -> (length, D): normalised, then zero-padded (or cut) to `length`."""
    x = np.asarray(x, np.float32)
    if mean is not None:
        x = (x - mean) / std
    out = np.zeros((length, x.shape[-1]), np.float32)
    t = min(length, x.shape[0])
    out[:t] = x[:t]
    return out


PRED_WINDOWS = ("match", "full")


class TextMotionEvalSource:
    """Random-access source (len, getitem) of protocol items for one (seed, repeat).

    Element i is a dict of numpy arrays: ``word_ids``, ``pos_ids`` (L+2,), ``sent_len``,
    ``caption_index``, ``motion`` (196, D) normalised and zero-padded, ``length``, ``offset``;
    with predictions also ``pred_motion``, ``pred_length``.

    Predictions (`pred_features`, clip id or item name -> (T, D) unnormalised):
    ``pred_window="match"`` (reconstructions) cuts the prediction of the clip like the ground truth
    (the item's time range, then the same crop window when it fits, else the same random draws
    applied to the prediction's own length); ``"full"`` (generations) uses the prediction of the
    item name (else of the clip) whole, cut to 196 frames.
    """

    def __init__(
        self,
        items: Sequence[EvalItem],
        features: Mapping[str, np.ndarray],
        vocab: Vocabulary,
        mean: np.ndarray | None,
        std: np.ndarray | None,
        seed: int,
        repeat: int = 0,
        pred_features: Mapping[str, np.ndarray] | None = None,
        pred_window: str = "match",
        max_motion_length: int = MAX_MOTION_LENGTH,
        unit_length: int = UNIT_LENGTH,
        max_text_len: int = MAX_TEXT_LEN,
    ):
        if pred_window not in PRED_WINDOWS:
            raise ValueError(f"pred_window must be one of {PRED_WINDOWS}, got {pred_window!r}")
        self.items = list(items)
        self.features = features
        self.vocab = vocab
        self.mean = None if mean is None else np.asarray(mean, np.float32)
        self.std = None if std is None else np.asarray(std, np.float32)
        self.seed, self.repeat = int(seed), int(repeat)
        self.pred_features = pred_features
        self.pred_window = pred_window
        self.max_motion_length = max_motion_length
        self.unit_length = unit_length
        self.max_text_len = max_text_len
        self._text_cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, int]] = {}

    def __len__(self) -> int:
        return len(self.items)

    def draws(self, index: int) -> tuple[int, float, float]:
        """(caption index, length coin, offset uniform) of item `index`."""
        item = self.items[index]
        rng = item_rng(self.seed, self.repeat, index)
        return int(rng.integers(len(item.captions))), float(rng.random()), float(rng.random())

    def _text(self, index: int, cap: int):
        key = (index, cap)
        if key not in self._text_cache:
            caption = self.items[index].captions[cap]
            self._text_cache[key] = encode_tokens(
                caption_tokens(caption), self.vocab, self.max_text_len
            )
        return self._text_cache[key]

    def _pred(
        self, item: EvalItem, offset: int, m: int, coin: float, offset_u: float
    ) -> tuple[np.ndarray, int]:
        assert self.pred_features is not None
        if self.pred_window == "full":
            x = self.pred_features.get(item.name)
            if x is None:
                x = self.pred_features[item.clip_id]
            x = np.asarray(x)[: self.max_motion_length]
            return x, x.shape[0]
        x = np.asarray(self.pred_features[item.clip_id])[item.start : item.stop]
        if offset + m <= x.shape[0]:
            return x[offset : offset + m], m
        p_off, p_m = crop_window(x.shape[0], coin, offset_u, self.unit_length)
        return x[p_off : p_off + p_m], p_m

    def crop(self, index: int) -> tuple[int, int]:
        """(offset into the item's time range, length) of item `index`'s crop in this repeat."""
        item = self.items[index]
        _, coin, offset_u = self.draws(index)
        return crop_window(item.stop - item.start, coin, offset_u, self.unit_length)

    def __getitem__(self, index: int) -> dict:
        index = int(index)
        item = self.items[index]
        cap, coin, offset_u = self.draws(index)
        word_ids, pos_ids, sent_len = self._text(index, cap)
        clip = np.asarray(self.features[item.clip_id])[item.start : item.stop]
        offset, m = self.crop(index)
        out = {
            "index": np.int32(index),
            "caption_index": np.int32(cap),
            "word_ids": word_ids,
            "pos_ids": pos_ids,
            "sent_len": np.int32(sent_len),
            "motion": normalize_pad(
                clip[offset : offset + m], self.mean, self.std, self.max_motion_length
            ),
            "length": np.int32(min(m, self.max_motion_length)),
            "offset": np.int32(offset),
        }
        if self.pred_features is not None:
            pred, p_len = self._pred(item, offset, m, coin, offset_u)
            out["pred_motion"] = normalize_pad(pred, self.mean, self.std, self.max_motion_length)
            out["pred_length"] = np.int32(min(p_len, self.max_motion_length))
        return out


def collate(elements: Sequence[dict]) -> dict:
    """Stack a list of source elements into a batch dict."""
    return {k: np.stack([np.asarray(e[k]) for e in elements]) for k in elements[0]}


# --------------------------------------------------------------------------------------------
# Prediction folders


def load_predictions(
    pred_dir: str | Path, items: Sequence[EvalItem], pred_window: str = "match"
) -> dict[str, np.ndarray]:
    """Predicted features for the items from PRED_DIR/new_joint_vecs/.

    "match": one file per clip id (ID.npy). "full": ITEM_NAME.npy (e.g. ``000123@2.npy`` for a
    time-tagged item) when present, else the clip's ID.npy. Missing files are reported together.
    """
    pred_dir = Path(pred_dir)
    if not (pred_dir / layout.FEATURES_DIR).is_dir():
        raise DataError(
            f"prediction folder {pred_dir}: no {layout.FEATURES_DIR}/ "
            "(expected the HumanML3D layout)"
        )
    out: dict[str, np.ndarray] = {}
    missing = []
    for it in items:
        names = [it.name, it.clip_id] if pred_window == "full" else [it.clip_id]
        for name in names:
            if name in out:
                break
            if (pred_dir / layout.FEATURES_DIR / f"{name}.npy").is_file():
                out[name] = layout.load_features(pred_dir, name)
                break
        else:
            missing.append(it.clip_id)
    if missing:
        shown = ", ".join(sorted(set(missing))[:10])
        raise DataError(
            f"prediction folder {pred_dir}: {len(set(missing))} clips have no prediction "
            f"in {layout.FEATURES_DIR}/ ({shown}{' ...' if len(set(missing)) > 10 else ''})"
        )
    return out


MM_DIR = "mm"


def load_mm_samples(pred_dir: str | Path, items: Sequence[EvalItem]) -> dict[str, list[np.ndarray]]:
    """Several samples per text for MultiModality: PRED_DIR/mm/<item name or clip id>/<k>.npy."""
    root = Path(pred_dir) / MM_DIR
    if not root.is_dir():
        return {}
    out = {}
    for it in items:
        for name in (it.name, it.clip_id):
            folder = root / name
            if folder.is_dir():
                files = sorted(folder.glob("*.npy"))
                out[it.name] = [layout.validate_features(layout.load_npy(f), str(f)) for f in files]
                break
    return out
