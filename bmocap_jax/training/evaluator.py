"""Train a text-motion evaluator on any HumanML3D-layout dataset with captions, and load one.

The recipe is Guo et al.'s (text-to-motion), in two stages run one after the other by one
command and one step counter (resumable at any step):

1. Movement auto-encoder (`movement_steps`): the movement encoder (features without the 4
   foot-contact dims -> T/4 latents) and a transposed-convolution decoder reconstruct random
   `movement_window`-frame windows of normalised features (all 263 dims), loss L1 +
   0.001 mean|z| + 0.001 L1(z[t+1] - z[t]), Adam. The reference trains this as its own
   "decomp" run; here it is the first stage of the same run. Dropout 0.2 is active here only.
2. Co-embedding (`steps`): the movement encoder is frozen; the text encoder (with the learned
   word embedding when text="vocab") and the motion encoder are trained on protocol items
   (random caption, length rounded to a multiple of 4, random crop, zero-padded to 196) with
   the contrastive margin loss: matched pairs d^2, mismatched pairs (motions shifted by a random
   1..B-1 within the batch) max(0, margin - d)^2, margin 10. Adam, the gradient norm clipped to
   0.5 separately for the text and the motion encoder, as the reference clips each network.
   (The reference draws the shift from 0..B-2, so a "mismatched" batch is occasionally the
   matched one; we never shift by 0.)

Every random choice is keyed by (seed, stream, step): batches, crops and shifts come from numpy
Generators seeded with [seed, stream id, step], dropout and initialisation from
`bmocap_jax.rng.stream_key`. A resumed run therefore continues exactly as an uninterrupted one.
The result is saved as an evaluator folder (`interop.t2m_evaluator.save_evaluator`): the same
torch-free format as converted official weights, with the Normalizer statistics (root and
foot-contact std divided by feat_bias = 5, as the evaluator's meta) and the vocabulary.

`load_evaluator(path) -> Evaluator` is the entry point for the rest of the project.
`Evaluator.embed_motions` takes *unnormalised* HumanML3D features by default (pass
`normalized=True` for features already normalised with `evaluator.mean/std`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from bmocap_jax import rng as rngs
from bmocap_jax.configs.evaluator import (
    EvaluatorModelConfig,
    EvaluatorTrainConfig,
    to_dict,
    train_config_from_dict,
)
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import io
from bmocap_jax.data import text_motion as tm
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.evaluation import evaluator as ev
from bmocap_jax.evaluation import metrics
from bmocap_jax.features.normalization import Normalizer, group_averaged_stats
from bmocap_jax.interop.t2m_evaluator import EvaluatorFiles, read_evaluator, save_evaluator
from bmocap_jax.training.checkpointing import Checkpointer, abstract_like
from bmocap_jax.training.logging import JsonlLogger, write_run_metadata
from bmocap_jax.training.state import TrainState

Array = jax.Array


def model_from_config(cfg: EvaluatorModelConfig) -> ev.TextMotionEvaluator:
    return ev.TextMotionEvaluator(**dataclasses.asdict(cfg))


# --------------------------------------------------------------------------------------------
# The evaluator as used by the rest of the project


@dataclasses.dataclass
class Evaluator:
    """A text-motion evaluator ready to embed motions and captions (numpy in, numpy out)."""

    model: ev.TextMotionEvaluator
    params: dict
    vocab: tm.Vocabulary
    word_vectors: np.ndarray  # (V, dim_word)
    mean: np.ndarray | None
    std: np.ndarray | None
    max_text_len: int = tm.MAX_TEXT_LEN
    max_motion_length: int = tm.MAX_MOTION_LENGTH
    batch_size: int = 32
    meta: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def from_files(cls, files: EvaluatorFiles) -> Evaluator:
        model = model_from_config(files.model)
        return cls(
            model=model,
            params=jax.tree.map(jnp.asarray, files.params),
            vocab=files.vocab,
            word_vectors=np.asarray(files.word_vectors, np.float32),
            mean=files.mean,
            std=files.std,
            max_text_len=int(files.meta.get("text", {}).get("max_text_len", tm.MAX_TEXT_LEN)),
            max_motion_length=int(files.meta.get("max_motion_length", tm.MAX_MOTION_LENGTH)),
            meta=files.meta,
        )

    @property
    def normalizer(self) -> Normalizer | None:
        return None if self.mean is None else Normalizer.create(self.mean, self.std)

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

    def prepare_motions(self, features, lengths=None, normalized: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """A list of (T_i, D) arrays, or (N, T, D) with lengths -> normalised, zero-padded (N, T_pad, D), lengths.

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
            lens = np.full(arr.shape[0], arr.shape[1], np.int32) if lengths is None else np.asarray(lengths, np.int32)
            clips = [arr[i, : lens[i]] for i in range(arr.shape[0])]
        if not normalized and self.mean is None:
            raise DataError("this evaluator has no normalisation statistics; pass normalized=True with features "
                            "normalised by the evaluator's meta mean/std")
        dim = self.model.dim_pose
        for i, c in enumerate(clips):
            if c.ndim != 2 or c.shape[1] != dim:
                raise DataError(f"motion {i}: shape {c.shape}, expected (T, {dim})")
        longest = int(lens.max()) if len(lens) else 0
        t_pad = max(self.max_motion_length, -(-longest // 4) * 4)
        mean = None if normalized else self.mean
        std = None if normalized else self.std
        out = np.stack([tm.normalize_pad(c[: lens[i]], mean, std, t_pad) for i, c in enumerate(clips)]) if clips \
            else np.zeros((0, t_pad, dim), np.float32)
        return out, lens

    def embed_motion_batch(self, motion_norm: np.ndarray, lengths: np.ndarray) -> np.ndarray:
        """Normalised, zero-padded (N, T, D) and lengths (N,) frames -> (N, dim_coemb)."""
        fn = functools.partial(ev.embed_motions, self.params, model=self.model)
        return _chunked(fn, self.batch_size, np.asarray(motion_norm, np.float32), np.asarray(lengths, np.int32))

    def embed_motions(self, features, lengths=None, normalized: bool = False) -> np.ndarray:
        """Motion embeddings (N, dim_coemb) of unnormalised features (or `normalized=True`)."""
        padded, lens = self.prepare_motions(features, lengths, normalized)
        return self.embed_motion_batch(padded, lens)

    # Texts -------------------------------------------------------------------------------------

    def embed_text_ids(self, word_ids, pos_ids, sent_len) -> np.ndarray:
        """(N, L) word ids, (N, L) POS ids, (N,) lengths -> (N, dim_coemb)."""
        word_vecs, pos_onehot = tm.text_inputs(word_ids, pos_ids, self.word_vectors)
        fn = functools.partial(ev.embed_texts, self.params, model=self.model)
        return _chunked(fn, self.batch_size, word_vecs, pos_onehot, np.asarray(sent_len, np.int32))

    def embed_texts(self, captions: Sequence[layout.Caption]) -> np.ndarray:
        """Caption embeddings (N, dim_coemb) from their word/POS tokens (see data.text_motion)."""
        word_ids, pos_ids, sent_len = tm.encode_captions(list(captions), self.vocab, self.max_text_len)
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


def load_evaluator(path: str | Path) -> Evaluator:
    """An evaluator folder (converted official weights or a trained evaluator) -> Evaluator."""
    path = Path(path)
    if (path / "evaluator" / "evaluator.json").is_file() and not (path / "evaluator.json").is_file():
        path = path / "evaluator"  # a training workdir
    return Evaluator.from_files(read_evaluator(path))


# --------------------------------------------------------------------------------------------
# Training data


@dataclasses.dataclass
class TrainingData:
    items: list[tm.EvalItem]
    val_items: list[tm.EvalItem]
    features: dict[str, np.ndarray]
    mean: np.ndarray
    std: np.ndarray
    vocab: tm.Vocabulary
    glove_vectors: np.ndarray | None
    stats_source: str


def _load_items(data_dir: Path, split: str, cfg: EvaluatorTrainConfig, required: bool) -> tuple[list, dict]:
    try:
        result = layout.load_split(data_dir, split, captions=True)
    except DataError:
        if required:
            raise
        return [], {}
    if result.problems:
        print(f"evaluator data [{split}]: {result.summary()}", file=sys.stderr)
    items = tm.build_eval_items(result.clips, cfg.min_motion_len, cfg.max_motion_len)
    return items, {c.id: c.features for c in result.clips}


def prepare_training_data(
    data_dir: str | Path, cfg: EvaluatorTrainConfig, vocab: tm.Vocabulary | None = None
) -> TrainingData:
    data_dir = Path(data_dir)
    items, feats = _load_items(data_dir, cfg.split, cfg, required=True)
    if len(items) < cfg.batch_size:
        raise DataError(
            f"{data_dir} [{cfg.split}]: {len(items)} usable text-motion items ({cfg.min_motion_len} <= frames < "
            f"{cfg.max_motion_len}, with captions); training needs at least batch_size = {cfg.batch_size}"
        )
    val_items, val_feats = _load_items(data_dir, cfg.val_split, cfg, required=False)
    feats.update(val_feats)
    try:
        mean, std = layout.load_mean_std(data_dir)
        source = "Mean.npy/Std.npy of the dataset"
    except DataError:
        train_ids = {it.clip_id for it in items}
        stack = np.concatenate([feats[i] for i in sorted(train_ids)])
        mean, std = group_averaged_stats(stack)
        source = "computed from the training split"
    scaled = Normalizer.evaluator_scaled(mean, std, cfg.feat_bias)
    glove = None
    if cfg.text == "glove":
        if not cfg.glove_dir:
            raise ConfigError(
                "text='glove' needs the official GloVe files: --set glove_dir=DIR (folder with "
                "our_vab_data.npy, our_vab_words.pkl, our_vab_idx.pkl), or --set text=vocab to learn a vocabulary"
            )
        vocab_g, glove = tm.load_glove(cfg.glove_dir)
        if glove.shape[1] != cfg.model.dim_word:
            raise ConfigError(f"GloVe vectors are {glove.shape[1]}-d but model.dim_word = {cfg.model.dim_word}")
        vocab = vocab_g
    elif cfg.text == "vocab":
        if vocab is None:
            vocab = tm.build_vocabulary((c for it in items for c in it.captions), cfg.min_word_count)
    else:
        raise ConfigError(f"text must be 'glove' or 'vocab', got {cfg.text!r}")
    return TrainingData(items, val_items, feats, np.asarray(scaled.mean), np.asarray(scaled.std), vocab, glove, source)


def contrastive_batch(data: TrainingData, cfg: EvaluatorTrainConfig, seed: int, step: int,
                      items: Sequence[tm.EvalItem] | None = None, indices: np.ndarray | None = None) -> dict:
    """One co-embedding batch of step `step` (protocol crops) plus the mismatch shift."""
    items = data.items if items is None else items
    rng = np.random.default_rng([seed, rngs.stream_id("data"), step])
    if indices is None:
        indices = rng.choice(len(items), cfg.batch_size, replace=len(items) < cfg.batch_size)
    src = tm.TextMotionEvalSource(items, data.features, data.vocab, data.mean, data.std, seed=seed, repeat=step,
                                  max_motion_length=cfg.max_motion_length, unit_length=cfg.model.unit_length,
                                  max_text_len=cfg.max_text_len)
    batch = tm.collate([src[int(i)] for i in indices])
    batch["shift"] = np.int32(rng.integers(1, cfg.batch_size))
    return batch


def movement_batch(data: TrainingData, cfg: EvaluatorTrainConfig, seed: int, step: int) -> np.ndarray:
    """(B, window, D) normalised random windows for the movement auto-encoder."""
    rng = np.random.default_rng([seed, rngs.stream_id("data"), step])
    w = cfg.movement_window
    out = np.zeros((cfg.movement_batch_size, w, cfg.model.dim_pose), np.float32)
    picks = rng.integers(len(data.items), size=cfg.movement_batch_size)
    for row, k in enumerate(picks):
        it = data.items[int(k)]
        x = data.features[it.clip_id][it.start : it.stop]
        start = int(rng.integers(0, max(x.shape[0] - w, 0) + 1))
        out[row] = tm.normalize_pad(x[start : start + w], data.mean, data.std, w)
    return out


# --------------------------------------------------------------------------------------------
# Losses and steps


def contrastive_loss(text_emb: Array, motion_emb: Array, shift: Array, margin: float) -> tuple[Array, dict]:
    """Matched pairs d^2; mismatched (motions rolled by `shift`) max(0, margin - d)^2; batch means."""
    def dist(a, b):
        return jnp.linalg.norm(a - b + 1e-6, axis=-1)  # as torch pairwise_distance (eps 1e-6)

    pos = jnp.mean(dist(text_emb, motion_emb) ** 2)
    mis = jnp.roll(motion_emb, -shift, axis=0)  # row i pairs with motion (i + shift) % B
    neg = jnp.mean(jnp.maximum(margin - dist(text_emb, mis), 0.0) ** 2)
    return pos + neg, {"loss_pos": pos, "loss_neg": neg}


def _split_match_params(params: dict) -> tuple[dict, dict]:
    text = {"text_encoder": params["evaluator"]["text_encoder"]}
    if "word_embedding" in params:
        text["word_embedding"] = params["word_embedding"]
    return text, {"motion_encoder": params["evaluator"]["motion_encoder"]}


def _merge_match_params(params: dict, text: dict, motion: dict) -> dict:
    evaluator = dict(params["evaluator"], text_encoder=text["text_encoder"], motion_encoder=motion["motion_encoder"])
    out = dict(params, evaluator=evaluator)
    if "word_embedding" in text:
        out["word_embedding"] = text["word_embedding"]
    return out


@dataclasses.dataclass(frozen=True)
class StepSettings:
    """The config fields the compiled steps depend on (so runs that differ only in step counts,
    logging or data share one compilation within a process)."""

    model: ev.TextMotionEvaluator
    movement_dropout: float
    movement_lr: float
    lambda_sparsity: float
    lambda_smooth: float
    lr: float
    grad_clip: float
    margin: float

    @classmethod
    def from_config(cls, cfg: EvaluatorTrainConfig) -> StepSettings:
        return cls(model_from_config(cfg.model), cfg.movement_dropout, cfg.movement_lr, cfg.lambda_sparsity,
                   cfg.lambda_smooth, cfg.lr, cfg.grad_clip, cfg.margin)


@functools.lru_cache(maxsize=8)
def _steps_for(settings: StepSettings) -> _Steps:
    return _Steps(settings)


class _Steps:
    """The jitted train and eval steps for one StepSettings."""

    def __init__(self, settings: StepSettings):
        self.s = settings
        self.model = settings.model
        m = self.model
        self.decoder = ev.MovementConvDecoder(m.dim_movement_enc_hidden, m.dim_pose)
        self.encoder = ev.MovementConvEncoder(
            m.dim_movement_enc_hidden, m.dim_movement_latent, settings.movement_dropout)
        self.tx_movement = optax.adam(settings.movement_lr)
        self.tx_text = optax.chain(optax.clip_by_global_norm(settings.grad_clip), optax.adam(settings.lr))
        self.tx_motion = optax.chain(optax.clip_by_global_norm(settings.grad_clip), optax.adam(settings.lr))
        self.movement_step = jax.jit(self._movement_step)
        self.match_step = jax.jit(self._match_step)
        self.match_eval = jax.jit(self._match_forward)

    def init(self, key: Array, vocab_size: int | None) -> TrainState:
        """Fresh state; vocab_size None means fixed (GloVe) word vectors, else a learned table."""
        k1, k2, k3 = jax.random.split(key, 3)
        m = self.model
        params = {"evaluator": ev.init_params(m, k1)}
        params["decoder"] = ev.torch_like_init(self.decoder, k2, jnp.zeros((1, 4, m.dim_movement_latent)))
        if vocab_size is not None:
            seed = [int(v) for v in np.asarray(jax.random.key_data(k3)).ravel()]
            params["word_embedding"] = jnp.asarray(
                np.random.default_rng(seed).standard_normal((vocab_size, m.dim_word)), jnp.float32)
        movement = {"movement_encoder": params["evaluator"]["movement_encoder"], "decoder": params["decoder"]}
        text, motion = _split_match_params(params)
        opt_state = {"movement": self.tx_movement.init(movement), "text": self.tx_text.init(text),
                     "motion": self.tx_motion.init(motion)}
        return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=opt_state, collections={})

    def _movement_loss(self, movement: dict, x: Array, key: Array):
        z = self.encoder.apply({"params": movement["movement_encoder"]}, x[..., : self.model.dim_pose - 4],
                               deterministic=False, rngs={"dropout": key})
        recon = self.decoder.apply({"params": movement["decoder"]}, z)
        rec = jnp.mean(jnp.abs(recon - x))
        sparsity = jnp.mean(jnp.abs(z))
        smooth = jnp.mean(jnp.abs(z[:, 1:] - z[:, :-1]))
        loss = rec + self.s.lambda_sparsity * sparsity + self.s.lambda_smooth * smooth
        return loss, {"loss_rec": rec, "loss_sparsity": sparsity, "loss_smooth": smooth}

    def _movement_step(self, state: TrainState, x: Array, key: Array):
        p = state.params
        movement = {"movement_encoder": p["evaluator"]["movement_encoder"], "decoder": p["decoder"]}
        (loss, logs), grads = jax.value_and_grad(self._movement_loss, has_aux=True)(movement, x, key)
        updates, opt = self.tx_movement.update(grads, state.opt_state["movement"], movement)
        movement = optax.apply_updates(movement, updates)
        evaluator = dict(p["evaluator"], movement_encoder=movement["movement_encoder"])
        params = dict(p, evaluator=evaluator, decoder=movement["decoder"])
        new = state.replace(step=state.step + 1, params=params, opt_state=dict(state.opt_state, movement=opt))
        return new, dict(logs, loss=loss)

    def _match_forward(self, params: dict, batch: dict, glove: Array | None):
        table = params["word_embedding"] if glove is None else glove
        word_vecs = table[batch["word_ids"]]
        pos = jax.nn.one_hot(batch["pos_ids"], self.model.dim_pos_ohot)
        variables = {"params": params["evaluator"]}
        movements = jax.lax.stop_gradient(
            self.model.apply(variables, batch["motion"], method=ev.TextMotionEvaluator.movements))
        motion_emb = self.model.apply(
            variables, movements, batch["length"], method=ev.TextMotionEvaluator.embed_movements)
        text_emb = self.model.apply(
            variables, word_vecs, pos, batch["sent_len"], method=ev.TextMotionEvaluator.embed_texts)
        loss, logs = contrastive_loss(text_emb, motion_emb, batch["shift"], self.s.margin)
        return loss, (logs, text_emb, motion_emb)

    def _match_step(self, state: TrainState, batch: dict, glove: Array | None):
        text, motion = _split_match_params(state.params)

        def loss_fn(text, motion):
            return self._match_forward(_merge_match_params(state.params, text, motion), batch, glove)

        grad_fn = jax.value_and_grad(loss_fn, argnums=(0, 1), has_aux=True)
        (loss, (logs, _, _)), (g_text, g_motion) = grad_fn(text, motion)
        u_text, o_text = self.tx_text.update(g_text, state.opt_state["text"], text)
        u_motion, o_motion = self.tx_motion.update(g_motion, state.opt_state["motion"], motion)
        params = _merge_match_params(
            state.params, optax.apply_updates(text, u_text), optax.apply_updates(motion, u_motion))
        opt_state = dict(state.opt_state, text=o_text, motion=o_motion)
        logs = dict(logs, loss=loss, grad_norm_text=optax.tree.norm(g_text), grad_norm_motion=optax.tree.norm(g_motion))
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state), logs


EVAL_BATCH = 32  # R-precision batches of the protocol, whatever the training batch size


def validate(steps: _Steps, state: TrainState, data: TrainingData, cfg: EvaluatorTrainConfig, seed: int) -> dict:
    """Validation loss and R-precision (batches of 32) on fixed validation items (train items if
    the validation split has fewer than 32); {} when neither has 32 items."""
    items = data.val_items if len(data.val_items) >= EVAL_BATCH else data.items
    if len(items) < EVAL_BATCH:
        return {}
    glove = None if data.glove_vectors is None else jnp.asarray(data.glove_vectors)
    n_batches = max(1, min(cfg.eval_batches, len(items) // EVAL_BATCH))
    order = np.random.default_rng([seed, rngs.stream_id("eval")]).permutation(len(items))
    losses, texts, motions = [], [], []
    for b in range(n_batches):
        idx = order[b * EVAL_BATCH : (b + 1) * EVAL_BATCH]
        batch = contrastive_batch(data, cfg, seed, b, items=items, indices=idx)
        loss, (_, t, m) = steps.match_eval(state.params, batch, glove)
        losses.append(float(loss))
        texts.append(np.asarray(t))
        motions.append(np.asarray(m))
    t, m = np.concatenate(texts), np.concatenate(motions)
    rp = metrics.r_precision(t, m, EVAL_BATCH, 3)
    return {"val_loss": float(np.mean(losses)), "val_top1": float(rp[0]), "val_top3": float(rp[2]),
            "val_mm_dist": metrics.mm_dist(t, m), "val_split": "val" if items is data.val_items else "train"}


def _to_evaluator(state: TrainState, data: TrainingData, cfg: EvaluatorTrainConfig, model) -> Evaluator:
    params = jax.tree.map(np.asarray, state.params)
    table = np.asarray(params["word_embedding"]) if data.glove_vectors is None else data.glove_vectors
    return Evaluator(model=model, params=jax.tree.map(jnp.asarray, params["evaluator"]), vocab=data.vocab,
                     word_vectors=np.asarray(table, np.float32), mean=data.mean, std=data.std,
                     max_text_len=cfg.max_text_len, max_motion_length=cfg.max_motion_length)


def _check_resume(saved: dict, cfg: EvaluatorTrainConfig, where: Path) -> None:
    if not saved:
        return
    old = train_config_from_dict(saved)
    for name in ("model", "text", "glove_dir", "min_word_count", "split", "feat_bias", "movement_steps"):
        if getattr(old, name) != getattr(cfg, name):
            raise ConfigError(
                f"{where}: the checkpoint was trained with {name} = {getattr(old, name)!r}, "
                f"now {getattr(cfg, name)!r}; "
                "use a new --workdir (only steps and bookkeeping may change on resume)"
            )


def train_evaluator(
    data_dir: str | Path,
    workdir: str | Path,
    cfg: EvaluatorTrainConfig,
    seed: int = 0,
    progress: bool = True,
) -> Evaluator:
    """Train (or resume) an evaluator in `workdir`; the result goes to WORKDIR/evaluator/."""
    from tqdm import tqdm

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    vocab_path = workdir / "vocab.json"
    vocab = tm.Vocabulary(tuple(json.loads(vocab_path.read_text()))) if vocab_path.is_file() else None
    data = prepare_training_data(data_dir, cfg, vocab)
    if cfg.text == "vocab" and vocab is None:
        io.write_json(vocab_path, list(data.vocab.words))
    steps = _steps_for(StepSettings.from_config(cfg))
    model = steps.model
    glove = None if data.glove_vectors is None else jnp.asarray(data.glove_vectors)
    state = steps.init(rngs.stream_key(seed, "params"), len(data.vocab) if glove is None else None)
    total = cfg.movement_steps + cfg.steps
    ckpt = Checkpointer(workdir / "checkpoints")
    start = 0
    if ckpt.latest_step() is not None:
        _check_resume(ckpt.read_config(), cfg, workdir)
        state, data_state, _ = ckpt.restore(abstract_like(state))
        start = int(data_state.get("step", int(state.step)))
    write_run_metadata(workdir, to_dict(cfg), seed)
    config_dict = to_dict(cfg)
    last = {}
    with JsonlLogger(workdir / "log.jsonl") as log:
        if start:
            log.log({"event": "resume", "step": start})
        bar = tqdm(range(start, total), initial=start, total=total, desc="evaluator", disable=not progress)
        for step in bar:
            if step < cfg.movement_steps:
                x = movement_batch(data, cfg, seed, step)
                state, logs = steps.movement_step(state, x, rngs.stream_key(seed, "dropout", step))
                stage = "movement"
            else:
                batch = contrastive_batch(data, cfg, seed, step)
                state, logs = steps.match_step(state, batch, glove)
                stage = "match"
            done = step + 1
            if done % cfg.log_every == 0 or done == total:
                record = {"step": done, "stage": stage, **{k: float(v) for k, v in logs.items()}}
                if not np.isfinite(record["loss"]):
                    raise DataError(f"evaluator training diverged at step {done} (loss {record['loss']})")
                log.log(record)
                bar.set_postfix(stage=stage, loss=f"{record['loss']:.4f}")
            if stage == "match" and (done % cfg.eval_every == 0 or done == total):
                last = validate(steps, state, data, cfg, seed)
                if last:
                    log.log({"step": done, "stage": "val", **last})
            if done % cfg.save_every == 0 or done == total:
                ckpt.save(done, state, {"step": done}, config_dict)
    ckpt.close()
    evaluator = _to_evaluator(state, data, cfg, model)
    if not last and cfg.steps > 0:
        last = validate(steps, state, data, cfg, seed)
    provenance = {"source": "bmocap evaluator train", "data": Path(data_dir).name, "seed": seed,
                  "steps": int(state.step), "stats": data.stats_source, "feat_bias": cfg.feat_bias,
                  "validation": last, "config": config_dict}
    save_evaluator(workdir / "evaluator", evaluator.params, cfg.model, data.vocab, evaluator.word_vectors,
                   data.mean, data.std, text_kind=cfg.text, max_text_len=cfg.max_text_len,
                   max_motion_length=cfg.max_motion_length, provenance=provenance)
    evaluator.meta = json.loads((workdir / "evaluator" / "evaluator.json").read_text())
    return evaluator
