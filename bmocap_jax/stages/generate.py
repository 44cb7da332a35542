"""Generate stage: prompts -> text features -> tokens -> features -> joints, written per sample as
HumanML3D features and joints, a BVH and a GIF, with OUT/samples.json; and the generation
benchmark (docs/generator.md, "Generating").
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax import fileio
from bmocap_jax.data import bvh, pipelines
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.generator.inference import Generator
from bmocap_jax.generator.text import HashedTextEncoder, TextEncoderLike
from bmocap_jax.skeleton import topology as topo
from bmocap_jax.stages import generator as generator_stage
from bmocap_jax.stages import text_features
from bmocap_jax.stages import tokenizer as tokenizer_stage
from bmocap_jax.tokenizer.inference import Tokenizer

SAMPLES_FILE = "samples.json"
SAMPLES_FORMAT = "bmocap-samples"
SAMPLES_VERSION = 1
BVH_DIR = "bvh"
GIF_DIR = "gifs"
EMPTY_TOKEN = 1  # a row whose first pick is END becomes this one code (T2M-GPT's evaluators)
ENCODER_KINDS = ("hashed", "clip")


# --------------------------------------------------------------------------------------------
# Loading


def _is_workdir(path: Path) -> bool:
    return (path / "checkpoints").is_dir()


def load_generator_source(
    path: str | Path, n_head: int | None = None, checkpoint: str = "latest"
) -> Generator:
    """A generator from a training workdir (`stages.generator.load_generator`: its latest or
    best_fid checkpoint), T2M-GPT's transformer .pth or a folder converted by `bmocap
    import-t2mgpt`."""
    from bmocap_jax.interop import t2mgpt

    path = Path(path)
    if _is_workdir(path):
        generator = generator_stage.load_generator(path, checkpoint=checkpoint)
    elif checkpoint != "latest":
        raise ConfigError(
            f"--checkpoint {checkpoint} picks a checkpoint of a generator workdir; {path} is "
            "not one (give T2M-GPT's net_best_fid.pth itself)"
        )
    elif path.is_file() or t2mgpt.is_converted_folder(path):
        generator = t2mgpt.load_transformer(path, n_head=n_head)
    else:
        what = "does not exist" if not path.exists() else "holds no generator"
        raise DataError(
            f"{path}: {what}; expected a generator workdir (with checkpoints/, from 'bmocap "
            "generator train'), T2M-GPT's net_best_fid.pth or a folder converted by 'bmocap "
            "import-t2mgpt'"
        )
    return dataclasses.replace(generator, meta={**generator.meta, "path": str(path)})


def load_tokenizer_source(path: str | Path, meta: str | Path | None = None) -> Tokenizer:
    """A tokenizer from a training workdir (`stages.tokenizer.load_tokenizer`), T2M-GPT's VQ-VAE
    .pth or a converted folder; `meta` (mean.npy/std.npy) gives T2M-GPT weights their stats."""
    from bmocap_jax.interop import t2mgpt

    path = Path(path)
    if _is_workdir(path):
        if meta is not None:
            raise ConfigError(
                f"--meta is for T2M-GPT weights; the tokenizer workdir {path} has its own stats"
            )
        return tokenizer_stage.load_tokenizer(path)
    if path.is_file() or t2mgpt.is_converted_folder(path):
        return t2mgpt.load_vqvae(path, meta=meta)
    what = "does not exist" if not path.exists() else "holds no tokenizer"
    raise DataError(
        f"{path}: {what}; expected a tokenizer workdir (with checkpoints/, from 'bmocap tokenizer "
        "train'), T2M-GPT's VQ-VAE .pth or a folder converted by 'bmocap import-t2mgpt'"
    )


def check_tokenizer(generator: Generator, tokenizer: Tokenizer) -> str:
    """The tokenizer's hash after checking it is the generator's: same K, and (for a generator
    workdir) the very tokenizer whose tokens it was trained on."""
    where = generator.meta.get("path") or generator.meta.get("workdir") or "the generator"
    if tokenizer.num_codes != generator.config.num_codes:
        raise DataError(
            f"{where}: the generator predicts K = {generator.config.num_codes} codes, the "
            f"tokenizer has K = {tokenizer.num_codes}; give the tokenizer it was trained with"
        )
    have = tokenizer_stage.tokenizer_hash(tokenizer)
    want = generator.meta.get("tokenizer_hash")
    if want is not None and want != have:
        raise DataError(
            f"{where}: the generator was trained on tokens of tokenizer {want}, the given "
            f"tokenizer is {have}; give the tokenizer workdir that made its token folder"
        )
    return have


def _read_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        out = json.loads(path.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from exc
    return out if isinstance(out, dict) else None


def trained_text_encoder(generator: Generator) -> dict[str, Any] | None:
    """What the generator workdir's run.json says about the text features it was trained on:
    {"fingerprint", "kind", "name", "source"}; None for T2M-GPT weights or when nothing is
    recorded. run.json's `text_encoder` comes first; its text-feature cache's index.json fills
    in (or stands in for) the encoder's kind and name."""
    workdir = generator.meta.get("workdir")
    if not workdir:
        return None
    run = _read_json(Path(workdir) / "run.json") or {}
    config = run.get("config") if isinstance(run.get("config"), dict) else {}
    recorded = config.get("text_encoder")
    if isinstance(recorded, dict):
        recorded = recorded.get("fingerprint")
    cache = config.get("text_features")
    index = _read_json(Path(cache) / "index.json") if isinstance(cache, str) else None
    encoder = index.get("encoder") if index and isinstance(index.get("encoder"), dict) else {}
    if isinstance(recorded, str) and recorded:
        info = {"fingerprint": recorded, "source": str(Path(workdir) / "run.json")}
        if encoder.get("fingerprint") == recorded:
            info.update(kind=encoder.get("kind"), name=encoder.get("name"))
    elif encoder.get("fingerprint"):
        info = {
            "fingerprint": encoder["fingerprint"],
            "kind": encoder.get("kind"),
            "name": encoder.get("name"),
            "source": str(Path(cache) / "index.json"),
        }
    else:
        return None
    if not info.get("kind"):
        hashed = HashedTextEncoder(dim=generator.config.clip_dim)
        if info["fingerprint"] == hashed.fingerprint:
            info.update(kind="hashed", name=hashed.name)
    return info


def _describe(info: dict) -> str:
    name = info.get("name") or info.get("kind") or "an unnamed encoder"
    return f"{name} (fingerprint {info['fingerprint'][:12]})"


def _hint(info: dict) -> str:
    if info.get("kind") == "hashed":
        return "use --text-features-encoder hashed"
    if info.get("kind") == "clip":
        return "pass --clip with the checkpoint its text-feature cache was made with"
    return "use the encoder its text-feature cache was made with"


def resolve_text_encoder(
    generator: Generator,
    kind: str | None = None,
    clip: str | Path | None = None,
    batch_size: int = 32,
) -> tuple[TextEncoderLike, dict[str, Any]]:
    """The text encoder for the prompts, checked against the one the generator was trained
    with -> (encoder, {"kind", "name", "fingerprint", "checked", "trained_with"}).

    `kind` None picks the recorded one (CLIP when `clip` is given). A generator workdir's
    fingerprint must match; T2M-GPT's transformer takes CLIP ViT-B/32 features (not checkable).
    """
    if kind is not None and kind not in ENCODER_KINDS:
        raise ConfigError(f"text encoder must be one of {', '.join(ENCODER_KINDS)}, got {kind!r}")
    trained = trained_text_encoder(generator)
    workdir = generator.meta.get("workdir")
    if kind is None:
        if clip is not None:
            kind = "clip"
        elif trained is not None and trained.get("kind") in ENCODER_KINDS:
            kind = trained["kind"]
        elif workdir is None:
            raise ConfigError(
                "T2M-GPT's transformer was trained with CLIP ViT-B/32 text features: pass "
                "--clip ViT-B-32.pt"
            )
        elif trained is not None:
            raise ConfigError(
                f"{workdir}: the generator was trained with text features of "
                f"{_describe(trained)}; {_hint(trained)}"
            )
        else:
            raise ConfigError(
                f"{workdir}: its run.json records no text encoder; say which one it was trained "
                "with (--text-features-encoder hashed or --clip CKPT)"
            )
    encoder = text_features.build_encoder(kind, clip, batch_size)
    if trained is not None and trained["fingerprint"] != encoder.fingerprint:
        raise DataError(
            f"{workdir}: the generator was trained with text features of {_describe(trained)}, "
            f"not {encoder.name} (fingerprint {encoder.fingerprint[:12]}); {_hint(trained)}"
        )
    if int(encoder.dim) != generator.config.clip_dim:
        raise ConfigError(
            f"{encoder.name} gives {encoder.dim}-dim text features, the generator takes "
            f"{generator.config.clip_dim}"
        )
    info = {
        "kind": encoder.kind,
        "name": encoder.name,
        "fingerprint": encoder.fingerprint,
        "checked": trained is not None,
        "trained_with": trained,
    }
    return encoder, info


# --------------------------------------------------------------------------------------------
# Generating


def sample_tokens(
    generator: Generator,
    features: np.ndarray,
    n: int,
    seed: int | None,
    greedy: bool,
    prefix: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Text features (P, dim) -> (tokens (n * P, block_size - 1), lengths, empty (bool)) in one
    batched call; row s * P + p is sample s of prompt p. A row whose first pick is END becomes
    the single code EMPTY_TOKEN (flagged in `empty`). `prefix` (P, L) codes are continued
    instead of starting from nothing (every row of prompt p continues prefix[p])."""
    clip = np.tile(np.asarray(features, np.float32), (n, 1))
    key = None if greedy else jax.random.key(int(seed))
    forced = {}
    if prefix is not None:
        codes = np.tile(np.asarray(prefix, np.int32), (n, 1))
        forced = {"prefix": codes, "prefix_lengths": np.full(len(codes), codes.shape[1])}
    with jax.threefry_partitionable(True):  # a row's draws do not depend on the batch size
        tokens, lengths = generator.sample(
            jnp.asarray(clip), key, greedy=greedy, empty="keep", **forced
        )
    tokens, lengths = np.array(tokens), np.array(lengths)
    empty = lengths == 0
    tokens[empty, 0] = EMPTY_TOKEN
    lengths[empty] = 1
    return tokens, lengths, empty


def decode_tokens(
    tokenizer: Tokenizer, tokens: np.ndarray, lengths: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sampled tokens -> (features (B, T, 263) unnormalised, joints (B, T, 22, 3), frame mask
    (B, T)); frames past a row's 4 x length are padding (joints zero)."""
    normalized, mask = tokenizer.decode_samples_normalized(tokens, lengths)
    features = tokenizer.denormalize(normalized)
    joints = np.asarray(codec.decode(jnp.asarray(features), jnp.asarray(mask)))
    return features, joints, mask


def sample_id(prompt: int, sample: int) -> str:
    return f"{prompt:03d}_{sample:03d}"


def _check_request(prompts: Sequence[str], n: int, seed: int | None, greedy: bool) -> list[str]:
    if isinstance(prompts, str):
        prompts = [prompts]
    prompts = [p.strip() if isinstance(p, str) else p for p in prompts]
    if not prompts:
        raise ConfigError("no prompt given (--text \"a person walks forward\")")
    for i, p in enumerate(prompts):
        if not isinstance(p, str) or not p:
            raise ConfigError(f"prompt {i}: expected a non-empty text, got {p!r}")
    if int(n) < 1:
        raise ConfigError(f"--n must be at least 1, got {n}")
    if not greedy and seed is None:
        raise ConfigError("categorical sampling needs a seed (--seed S), or use --greedy")
    return prompts


def write_sample(
    out: Path,
    clip_id: str,
    features: np.ndarray,
    joints: np.ndarray,
    prompt: str,
    *,
    title: str,
    bvh_file: bool = True,
    gif: bool = True,
    gif_stride: int = 1,
) -> dict[str, str]:
    """One motion under OUT in HumanML3D layout (features, joints, caption), plus OUT/bvh/ID.bvh
    and OUT/gifs/ID.gif when asked -> the files written, relative to OUT."""
    from bmocap_jax.viz.render import render_motions

    layout.write_clip(
        out,
        clip_id,
        joints=joints,
        features=features,
        captions=[layout.Caption(prompt)] if prompt else None,
    )
    files = {
        "features": f"{layout.FEATURES_DIR}/{clip_id}.npy",
        "joints": f"{layout.JOINTS_DIR}/{clip_id}.npy",
    }
    if bvh_file:
        files["bvh"] = f"{BVH_DIR}/{clip_id}.bvh"
        bvh.write_bvh(out / files["bvh"], bvh.export_bvh(joints, where=clip_id))
    if gif:
        files["gif"] = f"{GIF_DIR}/{clip_id}.gif"
        render_motions(
            [joints], out / files["gif"], titles=[title], caption=prompt, stride=gif_stride
        )
    return files


def generate(
    generator: Generator,
    tokenizer: Tokenizer,
    encoder: TextEncoderLike,
    prompts: Sequence[str],
    n: int = 1,
    seed: int | None = 0,
    greedy: bool = False,
    out: str | Path = "samples",
    *,
    encoder_info: dict[str, Any] | None = None,
    bvh_files: bool = True,
    gifs: bool = True,
    gif_stride: int = 1,
    overwrite: bool = False,
    progress: bool = False,
) -> dict[str, Any]:
    """`n` samples per prompt, written under OUT; returns what OUT/samples.json holds.

    OUT/new_joint_vecs/ID.npy (T, 263), OUT/new_joints/ID.npy (T, 22, 3), OUT/texts/ID.txt and
    OUT/all.txt (a HumanML3D-layout dataset), OUT/bvh/ID.bvh, OUT/gifs/ID.gif; ID = PPP_SSS
    (prompt, sample), T = 4 x the sample's token count. `seed` keys the categorical draws
    (jax.random.key(seed)); `greedy` takes the argmax instead (then every sample of a prompt is
    the same). An OUT that holds samples.json is refused unless `overwrite`.
    """
    from tqdm import tqdm

    prompts = _check_request(prompts, n, seed, greedy)
    n = int(n)
    out = Path(out)
    if (out / SAMPLES_FILE).exists() and not overwrite:
        raise ConfigError(
            f"{out / SAMPLES_FILE} exists: choose another --out or pass --overwrite"
        )
    if gif_stride < 1:
        raise ConfigError(f"gif stride must be >= 1, got {gif_stride}")
    tok_hash = check_tokenizer(generator, tokenizer)
    tokenizer.stats()  # a tokenizer without stats cannot give raw features: say so before work
    features = np.asarray(encoder.encode(prompts), np.float32)
    if features.shape != (len(prompts), generator.config.clip_dim):
        raise ConfigError(
            f"{encoder.name} gave text features {features.shape}, the generator takes "
            f"({len(prompts)}, {generator.config.clip_dim})"
        )
    tokens, lengths, empty = sample_tokens(generator, features, n, seed, greedy)
    feats, joints, _ = decode_tokens(tokenizer, tokens, lengths)
    if not np.isfinite(feats).all():
        raise DataError("the decoded features are not finite (a broken tokenizer or generator?)")
    unit = tokenizer.downsampling
    samples, ids = [], []
    total = len(prompts) * n
    with tqdm(total=total, desc="writing samples", unit="sample", disable=not progress) as bar:
        for p, prompt in enumerate(prompts):
            for s in range(n):
                row = s * len(prompts) + p
                length = int(lengths[row])
                frames = length * unit
                clip_id = sample_id(p, s)
                files = write_sample(
                    out,
                    clip_id,
                    feats[row, :frames],
                    joints[row, :frames],
                    prompt,
                    title=f"{clip_id} ({'greedy' if greedy else f'seed {seed}'})",
                    bvh_file=bvh_files,
                    gif=gifs,
                    gif_stride=gif_stride,
                )
                samples.append(
                    {
                        "id": clip_id,
                        "prompt": prompt,
                        "prompt_index": p,
                        "sample": s,
                        "seed": None if greedy else int(seed),
                        "greedy": bool(greedy),
                        "row": row,
                        "num_tokens": length,
                        "frames": frames,
                        "empty_substituted": bool(empty[row]),
                        "tokens": tokens[row, :length].tolist(),
                        "files": files,
                    }
                )
                ids.append(clip_id)
                bar.update(1)
    layout.write_split(out, "all", ids)
    summary = {
        "format": SAMPLES_FORMAT,
        "version": SAMPLES_VERSION,
        "prompts": prompts,
        "n": n,
        "seed": None if greedy else int(seed),
        "greedy": bool(greedy),
        "generator": {
            "source": generator.meta.get("path") or generator.meta.get("workdir"),
            "num_codes": generator.config.num_codes,
            "block_size": generator.config.block_size,
        },
        "tokenizer_hash": tok_hash,
        "downsampling": unit,
        "text_encoder": encoder_info
        or {"kind": encoder.kind, "name": encoder.name, "fingerprint": encoder.fingerprint},
        "fps": float(topo.FPS),
        "samples": samples,
    }
    fileio.write_json(out / SAMPLES_FILE, summary)  # written last: OUT without it is unfinished
    return summary


# --------------------------------------------------------------------------------------------
# The generation benchmark (T2M-GPT's protocol)


def _generate_items(
    generator, tokenizer, encoder, texts: list[str], key_seed: int, greedy: bool = False
) -> list[np.ndarray]:
    """One sample per text (categorical, or the argmax), decoded to unnormalised features cut
    to its length."""
    feats = np.asarray(encoder.encode(texts), np.float32)
    tokens, lengths, _ = sample_tokens(generator, feats, 1, key_seed, greedy=greedy)
    motions, _, mask = decode_tokens(tokenizer, tokens, lengths)
    return [m[: int(k.sum())] for m, k in zip(motions, mask)]


def repeat_seed(seed: int, repeat: int) -> int:
    """The sampling seed of one benchmark repeat, drawn from (seed, repeat)."""
    key = jax.random.fold_in(jax.random.key(seed), repeat)
    return int(jax.random.randint(key, (), 0, 2**31 - 1))


def evaluate_generator(
    generator: Generator,
    tokenizer: Tokenizer,
    encoder: TextEncoderLike,
    evaluator,
    data_root: str | Path,
    split: str = "test",
    *,
    repeats: int = 20,
    seed: int = 0,
    mm_samples: int = 0,
    batch_size: int = 32,
    greedy: bool = False,
    progress: bool = False,
) -> dict:
    """FID, R-precision top 1/2/3, MM-Dist, Diversity (and MultiModality with `mm_samples`) of
    generations, with 95% intervals over `repeats`. Every repeat generates the test set anew
    (categorical sampling, key from (seed, repeat)) from the captions that repeat draws, as
    T2M-GPT's evaluation does; MultiModality uses `mm_samples` generations of each item's first
    caption (T2M-GPT: 30 for every test text). `greedy` takes the argmax instead (T2M-GPT's
    validation during training)."""
    from bmocap_jax.data import text_motion as tm
    from bmocap_jax.evaluation import protocol

    check_tokenizer(generator, tokenizer)
    loaded = layout.load_split(data_root, split, captions=True, min_frames=tokenizer.downsampling)
    data = pipelines.report_skipped(loaded, data_root, split, "the results' 'data'")
    items = tm.build_eval_items(loaded.clips)
    if len(items) < batch_size:
        raise DataError(
            f"{data_root} [{split}]: {len(items)} captioned clips with 40 <= frames < 200; "
            f"the protocol needs at least one batch of {batch_size}"
        )
    features = {c.id: c.features for c in loaded.clips}

    def generations(repeat: int, captions: list[int]) -> dict[str, np.ndarray]:
        texts = [it.captions[c].text for it, c in zip(items, captions)]
        key_seed = repeat_seed(seed, repeat)
        return dict(
            zip(
                [it.name for it in items],
                _generate_items(generator, tokenizer, encoder, texts, key_seed, greedy),
            )
        )

    mm = None
    if mm_samples:
        texts = [it.captions[0].text for it in items]
        mm = {it.name: [] for it in items}
        for s in range(mm_samples):
            drawn = _generate_items(generator, tokenizer, encoder, texts, 10_000 + s)
            for it, motion in zip(items, drawn):
                mm[it.name].append(motion)
    results = protocol.evaluate(
        evaluator, items, features, generations, mm_samples=mm, repeats=repeats, seed=seed,
        batch_size=batch_size, pred_window="full", progress=progress,
    )
    results["generator"] = {
        "workdir": generator.meta.get("workdir") or generator.meta.get("path"),
        "tokenizer_hash": generator.meta.get("tokenizer_hash"),
        "split": split, "items": len(items), "mm_samples": mm_samples, "greedy": greedy,
    }
    results["data"] = data
    return results


VALIDATION_METRICS = ("fid", "r_precision_top1", "r_precision_top3", "mm_dist", "diversity")


def fid_validation(
    tokenizer: Tokenizer,
    encoder: TextEncoderLike,
    evaluator,
    data_root: str | Path,
    split: str = "val",
    *,
    batch_size: int = 32,
    seed: int = 0,
) -> generator_stage.Validate:
    """The validation `bmocap generator train --val-data` runs: T2M-GPT's (greedy generations of
    the split, one pass) -> {fid, r_precision_top1/3, mm_dist, diversity}."""

    def validate(generator: Generator) -> dict:
        res = evaluate_generator(
            generator, tokenizer, encoder, evaluator, data_root, split, repeats=1, seed=seed,
            batch_size=batch_size, greedy=True,
        )
        return {k: res["pred"][k]["mean"] for k in VALIDATION_METRICS if k in res["pred"]}

    return validate
