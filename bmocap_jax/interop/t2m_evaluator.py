"""The text-motion evaluator's weights: official finest.tar -> Flax params, the torch-free
evaluator folder (`save_evaluator` / `read_evaluator`) and `load_evaluator`, which gives the one
`evaluation.inference.Evaluator` for converted and trained evaluators alike. Conversion rules and
the folder layout: docs/evaluation.md ("Official weights").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax import fileio
from bmocap_jax.configs.evaluator import EvaluatorModelConfig, model_config_from_dict
from bmocap_jax.data.text_motion import MAX_MOTION_LENGTH, MAX_TEXT_LEN, Vocabulary, load_glove
from bmocap_jax.errors import DataError
from bmocap_jax.evaluation.evaluator import model_from_config
from bmocap_jax.evaluation.inference import Evaluator
from bmocap_jax.interop.torch_checkpoint import (
    check_state_dict,
    flatten,
    load_meta_stats,
    load_torch_file,
    to_numpy_tree,
    unflatten,
)

FORMAT = "bmocap-text-motion-evaluator"
VERSION = 1
STATE_KEYS = ("movement_encoder", "motion_encoder", "text_encoder")


# --------------------------------------------------------------------------------------------
# Names and shapes of the official state dicts


def _gru_shapes(prefix: str, inp: int, h: int) -> dict[str, tuple[int, ...]]:
    out = {}
    for suffix in ("", "_reverse"):
        out[f"{prefix}.weight_ih_l0{suffix}"] = (3 * h, inp)
        out[f"{prefix}.weight_hh_l0{suffix}"] = (3 * h, h)
        out[f"{prefix}.bias_ih_l0{suffix}"] = (3 * h,)
        out[f"{prefix}.bias_hh_l0{suffix}"] = (3 * h,)
    return out


def _head_shapes(h: int, out: int) -> dict[str, tuple[int, ...]]:
    return {
        "output_net.0.weight": (h, 2 * h), "output_net.0.bias": (h,),
        "output_net.1.weight": (h,), "output_net.1.bias": (h,),
        "output_net.3.weight": (out, h), "output_net.3.bias": (out,),
    }


OFFICIAL_SIZES = EvaluatorModelConfig()


def expected_shapes(
    cfg: EvaluatorModelConfig = OFFICIAL_SIZES,
) -> dict[str, dict[str, tuple[int, ...]]]:
    """Official state-dict names -> shapes for each of the three networks."""
    mov_in, mh, ml = cfg.dim_pose - 4, cfg.dim_movement_enc_hidden, cfg.dim_movement_latent
    movement = {
        "main.0.weight": (mh, mov_in, 4),
        "main.0.bias": (mh,),
        "main.3.weight": (ml, mh, 4),
        "main.3.bias": (ml,),
        "out_net.weight": (ml, ml),
        "out_net.bias": (ml,),
    }
    h = cfg.dim_motion_hidden
    motion = {
        "input_emb.weight": (h, ml),
        "input_emb.bias": (h,),
        "hidden": (2, 1, h),
        **_gru_shapes("gru", h, h),
        **_head_shapes(h, cfg.dim_coemb_hidden),
    }
    t = cfg.dim_text_hidden
    text = {
        "pos_emb.weight": (cfg.dim_word, cfg.dim_pos_ohot),
        "pos_emb.bias": (cfg.dim_word,),
        "input_emb.weight": (t, cfg.dim_word),
        "input_emb.bias": (t,),
        "hidden": (2, 1, t),
        **_gru_shapes("gru", t, t),
        **_head_shapes(t, cfg.dim_coemb_hidden),
    }
    return {"movement_encoder": movement, "motion_encoder": motion, "text_encoder": text}


def infer_model_config(
    states: Mapping[str, Mapping[str, np.ndarray]], where: str = "checkpoint"
) -> EvaluatorModelConfig:
    """Sizes read from the tensors (falls back to a full name/shape report when names are
    missing)."""
    try:
        mov, mot, txt = (states[k] for k in STATE_KEYS)
        cfg = EvaluatorModelConfig(
            dim_pose=int(mov["main.0.weight"].shape[1]) + 4,
            dim_word=int(txt["pos_emb.weight"].shape[0]),
            dim_pos_ohot=int(txt["pos_emb.weight"].shape[1]),
            dim_movement_enc_hidden=int(mov["main.0.weight"].shape[0]),
            dim_movement_latent=int(mov["main.3.weight"].shape[0]),
            dim_text_hidden=int(txt["input_emb.weight"].shape[0]),
            dim_motion_hidden=int(mot["input_emb.weight"].shape[0]),
            dim_coemb_hidden=int(txt["output_net.3.weight"].shape[0]),
        )
    except (KeyError, IndexError, AttributeError):
        shapes = expected_shapes()
        for key in STATE_KEYS:
            if key not in states:
                raise DataError(
                    f"{where}: no {key!r} state dict (found {sorted(states)})"
                ) from None
            check_state_dict(dict(states[key]), shapes[key], f"{where} [{key}]")
        raise
    return cfg


# --------------------------------------------------------------------------------------------
# Conversion


def _linear(sd, name) -> dict:
    return {
        "kernel": np.asarray(sd[f"{name}.weight"], np.float32).T.copy(),
        "bias": np.asarray(sd[f"{name}.bias"], np.float32).copy(),
    }


def _gru(sd, prefix: str) -> dict:
    out = {"hidden": np.asarray(sd["hidden"], np.float32)[:, 0, :].copy()}
    for direction, suffix in (("forward", ""), ("backward", "_reverse")):
        out[direction] = {
            "w_ih": np.asarray(sd[f"{prefix}.weight_ih_l0{suffix}"], np.float32).T.copy(),
            "w_hh": np.asarray(sd[f"{prefix}.weight_hh_l0{suffix}"], np.float32).T.copy(),
            "b_ih": np.asarray(sd[f"{prefix}.bias_ih_l0{suffix}"], np.float32).copy(),
            "b_hh": np.asarray(sd[f"{prefix}.bias_hh_l0{suffix}"], np.float32).copy(),
        }
    return out


def _head(sd) -> dict:
    return {
        "linear_0": _linear(sd, "output_net.0"),
        "norm": {
            "scale": np.asarray(sd["output_net.1.weight"], np.float32).copy(),
            "bias": np.asarray(sd["output_net.1.bias"], np.float32).copy(),
        },
        "linear_1": _linear(sd, "output_net.3"),
    }


def _conv(sd, name) -> dict:
    return {
        "kernel": np.asarray(sd[f"{name}.weight"], np.float32).transpose(2, 1, 0).copy(),
        "bias": np.asarray(sd[f"{name}.bias"], np.float32).copy(),
    }


def convert_state_dicts(
    states: Mapping[str, Mapping[str, np.ndarray]], where: str = "checkpoint"
) -> tuple[dict, EvaluatorModelConfig]:
    """{'movement_encoder', 'motion_encoder', 'text_encoder'} torch state dicts (numpy) ->
    (params, sizes)."""
    cfg = infer_model_config(states, where)
    shapes = expected_shapes(cfg)
    for key in STATE_KEYS:
        check_state_dict(dict(states[key]), shapes[key], f"{where} [{key}]")
    mov, mot, txt = (states[k] for k in STATE_KEYS)
    params = {
        "movement_encoder": {
            "conv_0": _conv(mov, "main.0"),
            "conv_1": _conv(mov, "main.3"),
            "out_net": _linear(mov, "out_net"),
        },
        "motion_encoder": {
            "input_emb": _linear(mot, "input_emb"),
            "gru": _gru(mot, "gru"),
            "output_net": _head(mot),
        },
        "text_encoder": {
            "pos_emb": _linear(txt, "pos_emb"),
            "input_emb": _linear(txt, "input_emb"),
            "gru": _gru(txt, "gru"),
            "output_net": _head(txt),
        },
    }
    return params, cfg


def load_official_checkpoint(path: str | Path) -> tuple[dict, EvaluatorModelConfig]:
    """Read finest.tar (torch needed once) -> (Flax params, sizes)."""
    obj = load_torch_file(path)
    if not isinstance(obj, dict) or any(k not in obj for k in STATE_KEYS):
        found = sorted(obj) if isinstance(obj, dict) else type(obj).__name__
        raise DataError(
            f"{path}: expected a dict with keys {list(STATE_KEYS)} (the T2M evaluator's "
            f"finest.tar), found {found}"
        )
    states = {
        k: {n: v for n, v in to_numpy_tree(obj[k]).items() if isinstance(v, np.ndarray)}
        for k in STATE_KEYS
    }
    return convert_state_dicts(states, str(path))


# --------------------------------------------------------------------------------------------
# Torch-free evaluator folder


def _save_tensors(path: Path, tensors: dict[str, np.ndarray]) -> None:
    fileio.save_tensors(path, tensors, {"format": FORMAT})


def _load_tensors(path: Path) -> dict[str, np.ndarray]:
    return fileio.load_tensors(path, "an evaluator folder needs it")


@dataclasses.dataclass
class EvaluatorFiles:
    """Everything in an evaluator folder, as numpy."""

    params: dict
    model: EvaluatorModelConfig
    vocab: Vocabulary
    word_vectors: np.ndarray
    mean: np.ndarray | None
    std: np.ndarray | None
    meta: dict


def save_evaluator(
    out_dir: str | Path,
    params: Mapping,
    model: EvaluatorModelConfig,
    vocab: Vocabulary,
    word_vectors: np.ndarray,
    mean: np.ndarray | None = None,
    std: np.ndarray | None = None,
    text_kind: str = "glove",
    max_text_len: int = MAX_TEXT_LEN,
    max_motion_length: int = MAX_MOTION_LENGTH,
    provenance: dict | None = None,
) -> Path:
    """Write an evaluator folder (each file atomically; evaluator.json last)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    word_vectors = np.asarray(word_vectors, np.float32)
    if word_vectors.shape != (len(vocab), model.dim_word):
        raise DataError(
            f"word vectors {word_vectors.shape} do not match {len(vocab)} words x "
            f"dim_word {model.dim_word}"
        )
    _save_tensors(out / "params.safetensors", flatten(params))
    _save_tensors(out / "text.safetensors", {"word_vectors": word_vectors})
    fileio.write_json(out / "vocab.json", list(vocab.words))
    if mean is not None:
        stats = {"mean": np.asarray(mean, np.float32), "std": np.asarray(std, np.float32)}
        _save_tensors(out / "normalizer.safetensors", stats)
    elif (out / "normalizer.safetensors").exists():
        (out / "normalizer.safetensors").unlink()
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "model": dataclasses.asdict(model),
        "text": {"kind": text_kind, "max_text_len": max_text_len, "num_words": len(vocab)},
        "max_motion_length": max_motion_length,
        "normalizer": mean is not None,
        "provenance": provenance or {},
    }
    fileio.write_json(out / "evaluator.json", meta)
    return out


def read_evaluator(path: str | Path) -> EvaluatorFiles:
    """Read an evaluator folder written by `save_evaluator`; a missing, damaged or mismatched
    file is a DataError naming it."""
    from bmocap_jax.infra.checkpointing import describe_folder

    path = Path(path)
    meta_path = path / "evaluator.json"
    if meta_path.exists():
        fileio.check_file(meta_path, "an evaluator folder's description")
    else:
        if path.is_file():
            what = "is a file, expected an evaluator folder"
        elif not path.exists():
            what = "does not exist"
        else:
            other = describe_folder(path)
            what = (f"this is {other}, not an evaluator folder" if other
                    else "not an evaluator folder (no evaluator.json)")
        raise DataError(
            f"{path}: {what}. Convert the official weights with "
            "`bmocap evaluator convert` or train one with `bmocap evaluator train`."
        )
    meta = fileio.read_json(meta_path, "the evaluator's description")
    if not isinstance(meta, dict):
        raise DataError(f"{meta_path}: holds a {type(meta).__name__}, expected a JSON object")
    if meta.get("format") != FORMAT or _version(meta) > VERSION:
        raise DataError(
            f"{meta_path}: format {meta.get('format')!r} v{meta.get('version')} is not "
            f"{FORMAT} v<={VERSION}"
        )
    if not isinstance(meta.get("model"), dict):
        raise DataError(f"{meta_path}: no 'model' object (the evaluator's sizes)")
    model = model_config_from_dict(meta["model"])
    params = unflatten(_load_tensors(path / "params.safetensors"))
    words = fileio.read_json(path / "vocab.json", "an evaluator folder needs it")
    if not isinstance(words, list) or not all(isinstance(w, str) for w in words):
        raise DataError(f"{path / 'vocab.json'}: expected a JSON list of words")
    vectors = _load_tensors(path / "text.safetensors")
    if "word_vectors" not in vectors:
        raise DataError(f"{path / 'text.safetensors'}: no 'word_vectors' tensor")
    vectors = vectors["word_vectors"]
    mean = std = None
    if meta.get("normalizer"):
        stats = _load_tensors(path / "normalizer.safetensors")
        if not {"mean", "std"} <= set(stats):
            raise DataError(f"{path / 'normalizer.safetensors'}: expected 'mean' and 'std'")
        mean, std = stats["mean"], stats["std"]
    return EvaluatorFiles(params, model, Vocabulary(tuple(words)), vectors, mean, std, meta)


def _version(meta: dict) -> int:
    try:
        return int(meta.get("version", 0))
    except (TypeError, ValueError):
        return VERSION + 1  # unreadable: reported as not this format


def load_evaluator(path: str | Path) -> Evaluator:
    """An evaluator folder (converted official weights or a trained evaluator; a training workdir
    holding one in evaluator/ works too) -> the `Evaluator` wrapper."""
    path = Path(path)
    if (path / "evaluator" / "evaluator.json").is_file() and not (
        path / "evaluator.json"
    ).is_file():
        path = path / "evaluator"  # a training workdir
    files = read_evaluator(path)
    meta = files.meta
    text = meta.get("text") if isinstance(meta.get("text"), dict) else {}
    try:
        max_text_len = int(text.get("max_text_len", MAX_TEXT_LEN))
        max_motion_length = int(meta.get("max_motion_length", MAX_MOTION_LENGTH))
    except (TypeError, ValueError) as exc:
        raise DataError(f"{path / 'evaluator.json'}: max_text_len / max_motion_length are not "
                        f"integers ({exc})") from exc
    return Evaluator(
        model=model_from_config(files.model),
        params=jax.tree.map(jnp.asarray, files.params),
        vocab=files.vocab,
        word_vectors=np.asarray(files.word_vectors, np.float32),
        mean=files.mean,
        std=files.std,
        max_text_len=max_text_len,
        max_motion_length=max_motion_length,
        meta=meta,
    )


def convert_official(
    checkpoint: str | Path,
    out_dir: str | Path,
    glove_dir: str | Path,
    meta_dir: str | Path | None = None,
) -> Path:
    """finest.tar + GloVe files (+ the meta mean/std) -> an evaluator folder usable without torch.

    `meta_dir` holds the mean.npy/std.npy the official evaluator normalises with (shipped with the
    evaluator download, e.g. checkpoints/t2m/Comp_v6_KLD01/meta; already scaled by feat_bias, so
    used as they are). Without it the folder has no statistics and callers must pass features
    normalised by themselves.
    """
    params, model = load_official_checkpoint(checkpoint)
    vocab, vectors = load_glove(glove_dir)
    if vectors.shape[1] != model.dim_word:
        raise DataError(
            f"{glove_dir}: word vectors are {vectors.shape[1]}-d, "
            f"the checkpoint expects {model.dim_word}"
        )
    mean = std = None
    if meta_dir is not None:
        mean, std = load_meta_stats(meta_dir)
        if mean.shape != (model.dim_pose,) or std.shape != (model.dim_pose,):
            raise DataError(
                f"{meta_dir}: mean/std shapes {mean.shape}/{std.shape}, "
                f"expected ({model.dim_pose},)"
            )
    provenance = {
        "source": "official T2M evaluator",
        "checkpoint": Path(checkpoint).name,
        "checkpoint_sha256": fileio.file_sha256(checkpoint),
        "glove_dir": Path(glove_dir).name,
        "meta": None if meta_dir is None else str(Path(meta_dir).name),
    }
    return save_evaluator(
        out_dir, params, model, vocab, vectors, mean, std, text_kind="glove", provenance=provenance
    )
