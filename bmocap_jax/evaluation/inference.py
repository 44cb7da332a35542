"""`Evaluator`: the one inference wrapper of the text-motion evaluator (numpy in, numpy out),
for converted official weights and evaluators trained here alike (`interop.t2m_evaluator.
load_evaluator` reads both).
Motion methods say what they take: `*_raw` unnormalised HumanML3D features (normalised here with
the evaluator's own mean/std), `*_normalized` features already normalised with those statistics.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from collections.abc import Mapping, Sequence

import numpy as np

from bmocap_jax.data import text_motion as tm
from bmocap_jax.data.humanml3d import Caption
from bmocap_jax.errors import DataError
from bmocap_jax.evaluation import evaluator as ev


@dataclasses.dataclass
class Evaluator:
    """A text-motion evaluator with its params, vocabulary, word vectors and statistics."""

    model: ev.TextMotionEvaluator
    params: dict  # {'movement_encoder', 'motion_encoder', 'text_encoder'}
    vocab: tm.Vocabulary
    word_vectors: np.ndarray  # (V, dim_word)
    mean: np.ndarray | None  # (D,) the statistics of the *_raw methods; None: normalised input only
    std: np.ndarray | None
    max_text_len: int = tm.MAX_TEXT_LEN
    max_motion_length: int = tm.MAX_MOTION_LENGTH
    batch_size: int = 32
    meta: dict = dataclasses.field(default_factory=dict)

    @functools.cached_property
    def fingerprint(self) -> str:
        """Short hash of the weights, word vectors and statistics."""
        h = hashlib.sha256()
        for name, leaf in sorted(_flat_items(self.params)):
            h.update(name.encode())
            h.update(np.asarray(leaf, np.float32).tobytes())
        h.update(self.word_vectors.tobytes())
        for arr in (self.mean, self.std):
            if arr is not None:
                h.update(np.asarray(arr, np.float32).tobytes())
        return h.hexdigest()[:16]

    # Motions ---------------------------------------------------------------------------------

    def embed_motions_raw(self, features, lengths=None) -> np.ndarray:
        """Unnormalised features, a list of (T_i, D) or (N, T, D) with optional lengths ->
        (N, dim_coemb); needs the evaluator's statistics."""
        if self.mean is None:
            raise DataError(
                "this evaluator has no normalisation statistics (converted without --meta): "
                "use embed_motions_normalized with features normalised by the evaluator's "
                "meta mean/std"
            )
        return self.embed_motion_batch_normalized(
            *self._pad(features, lengths, self.mean, self.std)
        )

    def embed_motions_normalized(self, features, lengths=None) -> np.ndarray:
        """As `embed_motions_raw` for features already normalised with `mean`/`std`."""
        return self.embed_motion_batch_normalized(*self._pad(features, lengths, None, None))

    def embed_motion_batch_normalized(
        self, motion_norm: np.ndarray, lengths: np.ndarray
    ) -> np.ndarray:
        """Normalised, zero-padded (N, T, D) and lengths (N,) in frames -> (N, dim_coemb)."""
        fn = functools.partial(ev.embed_motions, self.params, model=self.model)
        return _chunked(
            fn, self.batch_size, np.asarray(motion_norm, np.float32), np.asarray(lengths, np.int32)
        )

    def _pad(self, features, lengths, mean, std) -> tuple[np.ndarray, np.ndarray]:
        """-> (N, T_pad, D) normalised with mean/std (None: as given), zero-padded, and lengths.

        T_pad is max_motion_length (196), or the longest clip rounded up to a multiple of 4 when
        longer (the official evaluator never saw more than 196 frames).
        """
        if isinstance(features, (list, tuple)):
            clips = [np.asarray(f, np.float32) for f in features]
            lens = np.array([c.shape[0] for c in clips] if lengths is None else lengths, np.int32)
        else:
            arr = np.asarray(features, np.float32)
            if arr.ndim != 3:
                raise DataError(f"features must be (N, T, D) or a list of (T, D), got {arr.shape}")
            lens = (
                np.full(arr.shape[0], arr.shape[1], np.int32)
                if lengths is None
                else np.asarray(lengths, np.int32)
            )
            clips = [arr[i, : lens[i]] for i in range(arr.shape[0])]
        dim = self.model.dim_pose
        for i, c in enumerate(clips):
            if c.ndim != 2 or c.shape[1] != dim:
                raise DataError(f"motion {i}: shape {c.shape}, expected (T, {dim})")
        longest = int(lens.max()) if len(lens) else 0
        t_pad = max(self.max_motion_length, -(-longest // 4) * 4)
        if not clips:
            return np.zeros((0, t_pad, dim), np.float32), lens
        return np.stack(
            [tm.normalize_pad(c[: lens[i]], mean, std, t_pad) for i, c in enumerate(clips)]
        ), lens

    # Texts -----------------------------------------------------------------------------------

    def embed_text_ids(self, word_ids, pos_ids, sent_len) -> np.ndarray:
        """(N, L) word ids, (N, L) POS ids, (N,) lengths -> (N, dim_coemb)."""
        word_vecs, pos_onehot = tm.text_inputs(word_ids, pos_ids, self.word_vectors)
        fn = functools.partial(ev.embed_texts, self.params, model=self.model)
        return _chunked(fn, self.batch_size, word_vecs, pos_onehot, np.asarray(sent_len, np.int32))

    def embed_texts(self, captions: Sequence[Caption]) -> np.ndarray:
        """Caption embeddings (N, dim_coemb) from their word/POS tokens (see data.text_motion)."""
        word_ids, pos_ids, sent_len = tm.encode_captions(
            list(captions), self.vocab, self.max_text_len
        )
        return self.embed_text_ids(word_ids, pos_ids, sent_len)


def _flat_items(tree, prefix=""):
    for k, v in tree.items():
        if isinstance(v, Mapping):
            yield from _flat_items(v, f"{prefix}{k}/")
        else:
            yield f"{prefix}{k}", v


def _chunked(fn, batch_size: int, *arrays: np.ndarray) -> np.ndarray:
    """Apply fn to fixed-size chunks (the last one padded by repeating row 0): one compile."""
    n = arrays[0].shape[0]
    outs = []
    for start in range(0, n, batch_size):
        part = [a[start : start + batch_size] for a in arrays]
        k = part[0].shape[0]
        if k < batch_size:
            part = [np.concatenate([p, np.repeat(p[:1], batch_size - k, axis=0)]) for p in part]
        outs.append(np.asarray(fn(*part))[:k])
    if not outs:
        raise DataError("nothing to embed (0 inputs)")
    return np.concatenate(outs)
