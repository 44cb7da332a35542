"""Continue stage: tokenize the first frames of a motion, let the generator continue its codes,
decode, and splice the real prefix onto the continuation; and the continuation benchmark over a
split (FID, R-precision, MM-Dist, Diversity of the spliced motions, and the velocity jump at the
seam against the real clip's). See docs/generator.md, "Continuing a motion".
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from bmocap_jax import fileio
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.data import pipelines
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.generator.inference import Generator
from bmocap_jax.generator.text import TextEncoderLike
from bmocap_jax.skeleton import topology as topo
from bmocap_jax.stages import generate as gen
from bmocap_jax.tokenizer.inference import Tokenizer

SUMMARY_FILE = "continuation.json"
SUMMARY_FORMAT = "bmocap-continuation"
SUMMARY_VERSION = 1


def check_prefix(prefix_frames: int, unit: int, max_tokens: int, frames: int | None = None,
                 where: str = "the motion") -> int:
    """The prefix's token count after checking the frame count: a positive multiple of the
    tokenizer's unit, leaving room for at least one generated token, within the motion."""
    n = int(prefix_frames)
    if n < unit or n % unit:
        below, above = max(n // unit, 1) * unit, (n // unit + 1) * unit
        raise ConfigError(
            f"--prefix-frames must be a positive multiple of the tokenizer's {unit} frames per "
            f"token, got {prefix_frames} (try {below} or {above})"
        )
    tokens = n // unit
    if tokens > max_tokens - 1:
        raise ConfigError(
            f"a prefix of {n} frames is {tokens} tokens; the generator makes at most "
            f"{max_tokens} ({max_tokens * unit} frames), so at most {(max_tokens - 1) * unit} "
            "prefix frames leave room for a continuation"
        )
    if frames is not None and frames < n:
        raise DataError(f"{where}: {frames} frames, shorter than the {n}-frame prefix")
    return tokens


def prefix_codes(tokenizer: Tokenizer, prefixes: np.ndarray) -> np.ndarray:
    """Unnormalised prefixes (B, N, 263) -> codes (B, N / unit), each prefix encoded alone (what a
    live continuation sees: no future frames)."""
    return np.asarray(tokenizer.encode_raw(np.asarray(prefixes, np.float32)), np.int32)


def splice(
    tokenizer: Tokenizer,
    prefixes: np.ndarray,
    tokens: np.ndarray,
    lengths: np.ndarray,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Decode each row's whole token sequence (prefix codes + continuation: the decoder sees
    both) and keep the real prefix frames -> (features (T_b, 263), joints (T_b, 22, 3)) per row,
    T_b = max(N, unit x length_b)."""
    decoded, _, _ = gen.decode_tokens(tokenizer, tokens, lengths)
    n = prefixes.shape[1]
    unit = tokenizer.downsampling
    feats = []
    for row, length in enumerate(np.asarray(lengths)):
        frames = max(int(length) * unit, n)
        feats.append(
            np.concatenate([prefixes[row], decoded[row, n:frames]], 0).astype(np.float32)
        )
    return feats, decode_joints(feats)


def decode_joints(features: list[np.ndarray], pad_to: int = 200) -> list[np.ndarray]:
    """Joints (T_i, 22, 3) of motions of any lengths, decoded in one padded batch (one compile
    for every batch of up to `pad_to` frames, T2M-GPT's longest motion)."""
    width = max(pad_to, max(len(f) for f in features))
    batch = np.zeros((len(features), width, codec.FEATURE_DIM), np.float32)
    mask = np.zeros((len(features), width), bool)
    for i, f in enumerate(features):
        batch[i, : len(f)], mask[i, : len(f)] = f, True
    joints = np.asarray(codec.decode(jnp.asarray(batch), jnp.asarray(mask)))
    return [j[: len(f)] for j, f in zip(joints, features)]


def seam_jump(joints: np.ndarray, seam: int, fps: float = float(topo.FPS)) -> float:
    """Mean over joints of |v(seam) - v(seam - 1)| in m/s, v(t) = (J_t - J_{t-1}) x fps: the
    change of joint velocity where the continuation starts (NaN when no frame follows it)."""
    j = np.asarray(joints, np.float64)
    if seam < 2 or seam >= len(j):
        return float("nan")
    v_after, v_before = j[seam] - j[seam - 1], j[seam - 1] - j[seam - 2]
    return float(np.linalg.norm(v_after - v_before, axis=-1).mean() * fps)


def _caption_of(motion: Path) -> str | None:
    """The first caption of a HumanML3D clip file (ROOT/new_joint_vecs/ID.npy ->
    ROOT/texts/ID.txt), when there is one."""
    texts = motion.parent.parent / layout.TEXTS_DIR / f"{motion.stem}.txt"
    if motion.parent.name != layout.FEATURES_DIR or not texts.is_file():
        return None
    captions = layout.read_captions(texts)
    return captions[0].text if captions else None


def continue_motion(
    generator: Generator,
    tokenizer: Tokenizer,
    encoder: TextEncoderLike,
    motion: str | Path,
    prefix_frames: int,
    text: str | None = None,
    n: int = 1,
    seed: int | None = 0,
    greedy: bool = False,
    out: str | Path = "continued",
    *,
    encoder_info: dict[str, Any] | None = None,
    bvh_files: bool = True,
    gifs: bool = True,
    gif_stride: int = 1,
    overwrite: bool = False,
) -> dict[str, Any]:
    """`n` continuations of the first `prefix_frames` frames of `motion` (a HumanML3D feature
    file), written under OUT like `bmocap generate` writes samples (ID = 000, 001, ...), plus
    OUT/continuation.json. Without `text` the clip's own first caption is used when it sits in
    a HumanML3D folder, else the empty text (a fixed condition, as T2M-GPT needs one)."""
    motion = Path(motion)
    out = Path(out)
    if (out / SUMMARY_FILE).exists() and not overwrite:
        raise ConfigError(f"{out / SUMMARY_FILE} exists: choose another --out or pass --overwrite")
    if int(n) < 1:
        raise ConfigError(f"--n must be at least 1, got {n}")
    if not greedy and seed is None:
        raise ConfigError("categorical sampling needs a seed (--seed S), or use --greedy")
    tok_hash = gen.check_tokenizer(generator, tokenizer)
    features = layout.load_feature_file(motion, min_frames=3).astype(np.float32)
    unit = tokenizer.downsampling
    p_tokens = check_prefix(
        prefix_frames, unit, generator.config.block_size - 1, len(features), str(motion)
    )
    text_source = "given"
    if text is None:
        text, text_source = _caption_of(motion), "the clip's first caption"
        if text is None:
            text, text_source = "", "none (the empty text)"
    prefix = features[None, : int(prefix_frames)]
    codes = prefix_codes(tokenizer, prefix)
    cond = np.asarray(encoder.encode([text]), np.float32)
    tokens, lengths, _ = gen.sample_tokens(generator, cond, int(n), seed, greedy, prefix=codes)
    feats, joints = splice(tokenizer, np.repeat(prefix, int(n), 0), tokens, lengths)
    real_jump = seam_jump(decode_joints([features])[0], int(prefix_frames))
    samples, ids = [], []
    for s in range(int(n)):
        clip_id = f"{s:03d}"
        how = "greedy" if greedy else f"seed {seed}"
        files = gen.write_sample(
            out, clip_id, feats[s], joints[s], text,
            title=f"{motion.stem} + {clip_id} ({how}, seam at {prefix_frames})",
            bvh_file=bvh_files, gif=gifs, gif_stride=gif_stride,
        )
        new_tokens = int(lengths[s]) - p_tokens
        samples.append({
            "id": clip_id,
            "sample": s,
            "frames": len(feats[s]),
            "new_tokens": new_tokens,
            "new_frames": len(feats[s]) - int(prefix_frames),
            "tokens": tokens[s, : int(lengths[s])].tolist(),
            "seam_jump_m_s": seam_jump(joints[s], int(prefix_frames)),
            "files": files,
        })
        ids.append(clip_id)
    layout.write_split(out, "all", ids)
    summary = {
        "format": SUMMARY_FORMAT,
        "version": SUMMARY_VERSION,
        "motion": str(motion),
        "motion_frames": len(features),
        "prefix_frames": int(prefix_frames),
        "prefix_tokens": codes[0].tolist(),
        "text": text,
        "text_source": text_source,
        "n": int(n),
        "seed": None if greedy else int(seed),
        "greedy": bool(greedy),
        "real_seam_jump_m_s": real_jump,
        "tokenizer_hash": tok_hash,
        "text_encoder": encoder_info
        or {"kind": encoder.kind, "name": encoder.name, "fingerprint": encoder.fingerprint},
        "samples": samples,
    }
    fileio.write_json(out / SUMMARY_FILE, summary)  # last: OUT without it is unfinished
    return summary


def evaluate_continuation(
    generator: Generator,
    tokenizer: Tokenizer,
    encoder: TextEncoderLike,
    evaluator,
    data_root: str | Path,
    prefix_frames: int,
    split: str = "test",
    *,
    repeats: int = 20,
    seed: int = 0,
    batch_size: int = 32,
    progress: bool = False,
) -> dict:
    """The continuation benchmark: every item of the split (T2M-GPT's 40 <= frames < 200) keeps
    its first `prefix_frames` real frames and is continued from their codes under the caption
    the repeat draws; FID, R-precision, MM-Dist and Diversity of the spliced motions with 95%
    intervals, and the velocity jump at the seam (m/s) against the real clips' at that frame."""
    from bmocap_jax.data import text_motion as tm
    from bmocap_jax.evaluation import protocol

    gen.check_tokenizer(generator, tokenizer)
    unit = tokenizer.downsampling
    check_prefix(prefix_frames, unit, generator.config.block_size - 1)
    n_pre = int(prefix_frames)
    loaded = layout.load_split(data_root, split, captions=True, min_frames=unit)
    data = pipelines.report_skipped(loaded, data_root, split, "the results' 'data'")
    items = [it for it in tm.build_eval_items(loaded.clips) if it.num_frames > n_pre + 2]
    if len(items) < batch_size:
        raise DataError(
            f"{data_root} [{split}]: {len(items)} captioned items with 40 <= frames < 200 and "
            f"more than {n_pre + 2} frames; the protocol needs at least one batch of {batch_size}"
        )
    features = {c.id: c.features for c in loaded.clips}
    real = [features[it.clip_id][it.start : it.stop] for it in items]
    prefixes = np.stack([r[:n_pre] for r in real]).astype(np.float32)
    codes = prefix_codes(tokenizer, prefixes)
    real_jumps = [seam_jump(j, n_pre) for j in decode_joints(real)]
    jumps: list[float] = []
    no_continuation = []

    def continuations(repeat: int, captions: list[int]) -> dict[str, np.ndarray]:
        texts = [it.captions[c].text for it, c in zip(items, captions)]
        key_seed = gen.repeat_seed(seed, repeat)
        cond = np.asarray(encoder.encode(texts), np.float32)
        tokens, lengths, _ = gen.sample_tokens(generator, cond, 1, key_seed, False, prefix=codes)
        feats, joints = splice(tokenizer, prefixes, tokens, lengths)
        no_continuation.append(int(np.sum(np.asarray(lengths) <= codes.shape[1])))
        jumps.extend(seam_jump(j, n_pre) for j in joints)
        return {it.name: f for it, f in zip(items, feats)}

    results = protocol.evaluate(
        evaluator, items, features, continuations, repeats=repeats, seed=seed,
        batch_size=batch_size, pred_window="full", progress=progress,
    )
    gen_jumps = np.asarray(jumps, np.float64)
    real_mean = float(np.nanmean(real_jumps))
    results["seam"] = {
        "prefix_frames": n_pre,
        "generated_jump_m_s": float(np.nanmean(gen_jumps)) if np.isfinite(gen_jumps).any()
        else float("nan"),
        "real_jump_m_s": real_mean,
        "ratio": float(np.nanmean(gen_jumps) / real_mean) if real_mean > 0 else float("nan"),
        "no_continuation": int(sum(no_continuation)),
        "samples": int(len(gen_jumps)),
    }
    results["continuation"] = {
        "workdir": generator.meta.get("workdir") or generator.meta.get("path"),
        "tokenizer_hash": generator.meta.get("tokenizer_hash"),
        "split": split,
        "items": len(items),
    }
    results["data"] = data
    return results
