"""Pretrained T2M-GPT checkpoints (VQ-VAE, transformer) -> Flax, and the torch-free folder format:
name maps, shape inference and checks, conversion, codebook seeding and the loaders
(`load_vqvae` returns a `tokenizer.inference.Tokenizer`, `load_transformer` a
`generator.inference.Generator`). See docs/interop.md.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax import fileio
from bmocap_jax.configs.tokenizer import ModelConfig, QuantizerConfig, TokenizerConfig
from bmocap_jax.errors import ConfigError, DataError
from bmocap_jax.features.normalization import Normalizer
from bmocap_jax.generator import gpt as gpt_lib
from bmocap_jax.generator.inference import Generator
from bmocap_jax.interop.torch_checkpoint import (
    check_state_dict,
    flatten,
    load_meta_stats,
    load_state_dict,
    unflatten,
)
from bmocap_jax.tokenizer import steps
from bmocap_jax.tokenizer.inference import Tokenizer

Array = jax.Array

FORMAT = "bmocap-t2mgpt"
VERSION = 1
MANIFEST = "t2mgpt.json"
VQ_FILE = "vqvae.safetensors"
GPT_FILE = "transformer.safetensors"
NORMALIZER_FILE = "normalizer.safetensors"
EVALUATOR_DIR = "evaluator"
VQ_KEY = "net"  # torch.save({'net': state_dict}) in T2M-GPT's train_vq.py
GPT_KEY = "trans"  # torch.save({'trans': state_dict}) in train_t2m_trans.py
SINUSOID_TOLERANCE = 1e-4

# A map entry: torch name -> (Flax path (collection first), torch shape, conversion kind).
# Kinds: 'conv' (out, in, k) -> (k, in, out); 'linear' (out, in) -> (in, out); 'copy'.
NameMap = dict[str, tuple[tuple[str, ...], tuple[int, ...], str]]


# --------------------------------------------------------------------------------------------
# VQ-VAE: names, shapes, inference


def _conv(m: NameMap, torch_name: str, path: tuple[str, ...], out: int, inp: int, k: int) -> None:
    m[f"{torch_name}.weight"] = (path + ("kernel",), (out, inp, k), "conv")
    m[f"{torch_name}.bias"] = (path + ("bias",), (out,), "copy")


def _resnet(m: NameMap, torch_name: str, path: tuple[str, ...], width: int, depth: int) -> None:
    for j in range(depth):
        for conv, k in (("conv1", 3), ("conv2", 1)):
            _conv(m, f"{torch_name}.model.{j}.{conv}", path + (f"model_{j}", conv), width, width, k)


def vq_name_map(cfg: ModelConfig) -> NameMap:
    """Every entry of T2M-GPT's VQ state dict for `cfg`, with its Flax path and torch shape."""
    m: NameMap = {}
    w, d, n = cfg.width, cfg.code_dim, cfg.down_t
    enc, dec = "vqvae.encoder.model", "vqvae.decoder.model"
    pe, pd = ("params", "encoder"), ("params", "decoder")
    _conv(m, f"{enc}.0", pe + ("model_0",), w, cfg.input_dim, 3)
    for i in range(n):
        _conv(m, f"{enc}.{2 + i}.0", pe + (f"model_{2 + i}_0",), w, w, 2 * cfg.stride_t)
        _resnet(m, f"{enc}.{2 + i}.1", pe + (f"model_{2 + i}_1",), w, cfg.depth)
    _conv(m, f"{enc}.{2 + n}", pe + (f"model_{2 + n}",), d, w, 3)
    _conv(m, f"{dec}.0", pd + ("model_0",), w, d, 3)
    for i in range(n):
        _resnet(m, f"{dec}.{2 + i}.0", pd + (f"model_{2 + i}_0",), w, cfg.depth)
        _conv(m, f"{dec}.{2 + i}.2", pd + (f"model_{2 + i}_2",), w, w, 3)
    _conv(m, f"{dec}.{2 + n}", pd + (f"model_{2 + n}",), w, w, 3)
    _conv(m, f"{dec}.{4 + n}", pd + (f"model_{4 + n}",), cfg.input_dim, w, 3)
    m["vqvae.quantizer.codebook"] = (
        ("codebook", "quantizer", "codewords"),
        (cfg.num_codes, d),
        "copy",
    )
    return m


def vq_expected_shapes(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    return {name: shape for name, (_, shape, _) in vq_name_map(cfg).items()}


def _shape(sd: Mapping[str, Any], name: str) -> tuple[int, ...]:
    return tuple(int(s) for s in sd[name].shape)


def _require(sd: Mapping[str, Any], names: list[str], what: str, where: str) -> None:
    missing = [n for n in names if n not in sd]
    if missing:
        sample = ", ".join(sorted(sd)[:6]) + (" ..." if len(sd) > 6 else "")
        raise DataError(f"{where}: not a T2M-GPT {what} state dict: missing {', '.join(missing)} "
                        f"({len(sd)} entries found: {sample or 'none'})")


def infer_vq_config(sd: Mapping[str, Any], where: str = "checkpoint", *, dilation_growth: int = 3,
                    activation: str = "relu") -> ModelConfig:
    """ModelConfig from tensor shapes (dilation growth and activation cannot be seen: assumed)."""
    first, down, code = (
        "vqvae.encoder.model.0.weight",
        "vqvae.encoder.model.2.0.weight",
        "vqvae.quantizer.codebook",
    )
    _require(sd, [first, down, code], "VQ-VAE", where)
    down_t = 0
    while f"vqvae.encoder.model.{2 + down_t}.0.weight" in sd:
        down_t += 1
    depth = 0
    while f"vqvae.encoder.model.2.1.model.{depth}.conv1.weight" in sd:
        depth += 1
    width, input_dim, _ = _shape(sd, first)
    num_codes, code_dim = _shape(sd, code)
    return ModelConfig(
        input_dim=input_dim,
        width=width,
        code_dim=code_dim,
        num_codes=num_codes,
        down_t=down_t,
        stride_t=max(_shape(sd, down)[2] // 2, 1),
        depth=depth,
        dilation_growth=dilation_growth,
        activation=activation,
    )


def seed_codebook(codewords: np.ndarray, ema_count: float = 1.0) -> dict:
    """The 'codebook' collection of a loaded codebook: training continues from it (see module
    doc)."""
    cw = jnp.asarray(codewords, jnp.float32)
    count = jnp.full((cw.shape[0],), ema_count, jnp.float32)
    return {"quantizer": {"codewords": cw, "ema_sum": cw * count[:, None], "ema_count": count,
                          "initialized": jnp.ones((), bool)}}


def _convert_tensor(x: Any, kind: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float32)  # a view when already float32 (no copy)
    if kind == "conv":
        return a.transpose(2, 1, 0)
    if kind == "linear":
        return a.T
    return a


def _set(tree: dict, path: tuple[str, ...], value: Any) -> None:
    node = tree
    for p in path[:-1]:
        node = node.setdefault(p, {})
    node[path[-1]] = value


def _apply_map(sd: Mapping[str, Any], name_map: NameMap) -> dict:
    tree: dict = {}
    for name, (path, _, kind) in name_map.items():
        _set(tree, path, _convert_tensor(sd[name], kind))
    return tree


def convert_vq_state_dict(
    sd: Mapping[str, Any],
    where: str = "checkpoint",
    *,
    dilation_growth: int = 3,
    activation: str = "relu",
) -> tuple[dict, ModelConfig]:
    """T2M-GPT VQ state dict (numpy) -> ({'params': ..., 'codebook_raw': (K, D)}, ModelConfig).

    The tensors are views (no copies); `vq_variables` seeds the codebook collection.
    """
    cfg = infer_vq_config(sd, where, dilation_growth=dilation_growth, activation=activation)
    name_map = vq_name_map(cfg)
    check_state_dict(dict(sd), vq_expected_shapes(cfg), where)
    tree = _apply_map(sd, name_map)
    return {
        "params": tree["params"],
        "codebook_raw": tree["codebook"]["quantizer"]["codewords"],
    }, cfg


def vq_variables(converted: dict, ema_count: float = 1.0) -> dict:
    """{'params', 'codebook'} Flax variables from `convert_vq_state_dict`'s output."""
    params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), converted["params"])
    return {"params": params, "codebook": seed_codebook(converted["codebook_raw"], ema_count)}


# --------------------------------------------------------------------------------------------
# Transformer: names, shapes, inference


def _linear(
    m: NameMap, torch_name: str, path: tuple[str, ...], out: int, inp: int, bias: bool = True
) -> None:
    m[f"{torch_name}.weight"] = (path + ("kernel",), (out, inp), "linear")
    if bias:
        m[f"{torch_name}.bias"] = (path + ("bias",), (out,), "copy")


def _layer_norm(m: NameMap, torch_name: str, path: tuple[str, ...], dim: int) -> None:
    m[f"{torch_name}.weight"] = (path + ("scale",), (dim,), "copy")
    m[f"{torch_name}.bias"] = (path + ("bias",), (dim,), "copy")


def gpt_name_map(cfg: gpt_lib.GPTConfig) -> NameMap:
    """Every converted entry of T2M-GPT's transformer state dict (the dropped ones:
    `gpt_dropped`)."""
    m: NameMap = {}
    e, k = cfg.embed_dim, cfg.num_codes
    p = ("params",)
    m["trans_base.tok_emb.weight"] = (
        p + ("trans_base", "tok_emb", "embedding"),
        (k + 2, e),
        "copy",
    )
    _linear(m, "trans_base.cond_emb", p + ("trans_base", "cond_emb"), e, cfg.clip_dim)
    for half in ("trans_base", "trans_head"):
        for i in range(cfg.num_layers):
            t, f = f"{half}.blocks.{i}", p + (half, f"blocks_{i}")
            _layer_norm(m, f"{t}.ln1", f + ("ln1",), e)
            _layer_norm(m, f"{t}.ln2", f + ("ln2",), e)
            for name in ("key", "query", "value", "proj"):
                _linear(m, f"{t}.attn.{name}", f + ("attn", name), e, e)
            _linear(m, f"{t}.mlp.0", f + ("mlp_0",), cfg.fc_rate * e, e)
            _linear(m, f"{t}.mlp.2", f + ("mlp_2",), e, cfg.fc_rate * e)
    _layer_norm(m, "trans_head.ln_f", p + ("trans_head", "ln_f"), e)
    _linear(m, "trans_head.head", p + ("trans_head", "head"), k + 1, e, bias=False)
    return m


def gpt_dropped(cfg: gpt_lib.GPTConfig) -> dict[str, tuple[int, ...]]:
    """Entries accepted on load and not converted (checked, then dropped; see module doc)."""
    b, e = cfg.block_size, cfg.embed_dim
    out = {"trans_base.pos_embedding.weight": (b, e), "trans_base.pos_embed.embed": (b, 1, e)}
    for half in ("trans_base", "trans_head"):
        for i in range(cfg.num_layers):
            out[f"{half}.blocks.{i}.attn.mask"] = (1, 1, b, b)
    return out


def gpt_expected_shapes(cfg: gpt_lib.GPTConfig) -> dict[str, tuple[int, ...]]:
    return {
        **{name: shape for name, (_, shape, _) in gpt_name_map(cfg).items()},
        **gpt_dropped(cfg),
    }


def default_n_head(embed_dim: int) -> int:
    """embed_dim // 64 (T2M-GPT's two published widths: 1024 -> 16 heads, 512 -> 8)."""
    if embed_dim < 64 or embed_dim % 64:
        raise ConfigError(
            f"cannot guess n_head for embed_dim {embed_dim} (shapes do not show it): pass n_head"
        )
    return embed_dim // 64


def infer_gpt_config(sd: Mapping[str, Any], where: str = "checkpoint", *, n_head: int | None = None,
                     dropout: float = 0.1) -> gpt_lib.GPTConfig:
    head, cond, blocks = (
        "trans_head.head.weight",
        "trans_base.cond_emb.weight",
        "trans_base.blocks.0.mlp.0.weight",
    )
    _require(sd, [head, cond, blocks], "transformer", where)
    k1, e = _shape(sd, head)
    block = None
    for name, axis in (("trans_base.pos_embed.embed", 0), ("trans_base.blocks.0.attn.mask", -1),
                       ("trans_base.pos_embedding.weight", 0)):
        if name in sd:
            block = _shape(sd, name)[axis]
            break
    if block is None:
        _require(sd, ["trans_base.pos_embed.embed"], "transformer", where)
    layers = 0
    while f"trans_base.blocks.{layers}.ln1.weight" in sd:
        layers += 1
    hidden = _shape(sd, blocks)[0]
    heads = default_n_head(e) if n_head is None else int(n_head)
    if e % heads:
        raise ConfigError(f"{where}: n_head {heads} does not divide embed_dim {e}")
    return gpt_lib.GPTConfig(
        num_codes=k1 - 1,
        embed_dim=e,
        clip_dim=_shape(sd, cond)[1],
        block_size=block,
        num_layers=layers,
        n_head=heads,
        fc_rate=max(hidden // e, 1),
        dropout=dropout,
    )


def _check_fixed_buffers(sd: Mapping[str, Any], cfg: gpt_lib.GPTConfig, where: str) -> None:
    table = np.asarray(sd["trans_base.pos_embed.embed"], np.float32)[:, 0, :]
    gap = float(np.max(np.abs(table - gpt_lib.sinusoid_table(cfg.block_size, cfg.embed_dim))))
    if not gap <= SINUSOID_TOLERANCE:
        raise DataError(
            f"{where}: trans_base.pos_embed.embed is not the fixed sinusoid T2M-GPT uses "
            f"(max difference {gap:.3g}); this model cannot be reproduced"
        )
    tril = np.tril(np.ones((cfg.block_size, cfg.block_size), np.float32))
    bad = [n for n, s in gpt_dropped(cfg).items() if n.endswith("attn.mask")
           and not np.array_equal(np.asarray(sd[n], np.float32)[0, 0], tril)]
    if bad:
        raise DataError(f"{where}: attention masks are not causal: {', '.join(bad[:5])}")


def convert_gpt_state_dict(
    sd: Mapping[str, Any],
    where: str = "checkpoint",
    *,
    n_head: int | None = None,
    dropout: float = 0.1,
) -> tuple[dict, gpt_lib.GPTConfig]:
    """T2M-GPT transformer state dict (numpy) -> (Flax params (views, no copies), GPTConfig)."""
    cfg = infer_gpt_config(sd, where, n_head=n_head, dropout=dropout)
    check_state_dict(dict(sd), gpt_expected_shapes(cfg), where)
    _check_fixed_buffers(sd, cfg, where)
    return _apply_map(sd, gpt_name_map(cfg))["params"], cfg


def _build_vq(cfg: ModelConfig):
    return steps.build_model(cfg, QuantizerConfig())


def _tokenizer(
    cfg: ModelConfig, variables: dict, normalizer: Normalizer | None, meta: dict
) -> Tokenizer:
    return Tokenizer(_build_vq(cfg), variables, normalizer, TokenizerConfig(model=cfg), meta)


def is_converted_folder(path: str | Path) -> bool:
    return (Path(path) / MANIFEST).is_file()


def _source(path: Path, key: str, entries: int) -> dict:
    return {"file": path.name, "sha256": fileio.file_sha256(path), "key": key, "entries": entries}


def load_vqvae(path: str | Path, *, meta: str | Path | None = None, dilation_growth: int = 3,
               activation: str = "relu", ema_count: float = 1.0) -> Tokenizer:
    """A VQ-VAE from a T2M-GPT .pth (torch needed) or from a converted folder (no torch).

    `meta` (a folder with mean.npy/std.npy) gives the normalisation stats (a folder converted
    with --meta carries its own; `meta` replaces them).
    """
    path = Path(path)
    if path.is_dir():
        vq = _read_vq_folder(path, ema_count)
        if meta is not None:
            vq.normalizer = normalizer_from_meta(Path(meta), vq.config.model.input_dim)
        return vq
    sd = load_state_dict(path, VQ_KEY)
    converted, cfg = convert_vq_state_dict(
        sd, str(path), dilation_growth=dilation_growth, activation=activation
    )
    norm = None if meta is None else normalizer_from_meta(Path(meta), cfg.input_dim)
    info = {
        "source": _source(path, VQ_KEY, len(sd)),
        "assumed": {"dilation_growth": dilation_growth, "activation": activation},
    }
    return _tokenizer(cfg, vq_variables(converted, ema_count), norm, info)


def load_transformer(path: str | Path, *, n_head: int | None = None) -> Generator:
    """A transformer from a T2M-GPT .pth (torch needed) or from a converted folder (no torch).

    `n_head` overrides the default embed_dim // 64 for a .pth (a folder stores its own).
    """
    path = Path(path)
    if path.is_dir():
        return _read_gpt_folder(path)
    sd = load_state_dict(path, GPT_KEY)
    params, cfg = convert_gpt_state_dict(sd, str(path), n_head=n_head)
    params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params)
    info = {
        "source": _source(path, GPT_KEY, len(sd)),
        "n_head": "given" if n_head else "embed_dim // 64",
    }
    return Generator(gpt_lib.build_model(cfg), params, cfg, info)


# --------------------------------------------------------------------------------------------
# The torch-free folder


def _save_tensors(path: Path, tensors: dict[str, np.ndarray], part: str) -> None:
    fileio.save_tensors(path, tensors, {"format": FORMAT, "part": part})


def _load_tensors(path: Path) -> dict[str, np.ndarray]:
    return fileio.load_tensors(path, f"the folder's {MANIFEST} lists it")


def read_manifest(folder: str | Path) -> dict:
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.is_file():
        raise DataError(f"{folder}: not a converted T2M-GPT folder (no {MANIFEST}); "
                        "convert the checkpoints with `bmocap import-t2mgpt`")
    meta = fileio.read_json(path)
    if meta.get("format") != FORMAT or int(meta.get("version", 0)) > VERSION:
        raise DataError(
            f"{path}: format {meta.get('format')!r} v{meta.get('version')} "
            f"is not {FORMAT} v<={VERSION}"
        )
    return meta


def _part(folder: Path, name: str) -> dict:
    meta = read_manifest(folder)
    if not meta.get(name):
        have = [k for k in ("vqvae", "transformer", "normalizer", "evaluator") if meta.get(k)]
        raise DataError(
            f"{folder}: holds no {name} (it has: {', '.join(have) or 'nothing'}); "
            f"add it with `bmocap import-t2mgpt --{'vq' if name == 'vqvae' else 'trans'} "
            f"FILE --out {folder}`"
        )
    return meta


def _read_normalizer(folder: Path, meta: dict) -> Normalizer | None:
    if not meta.get("normalizer"):
        return None
    stats = _load_tensors(folder / meta["normalizer"]["file"])
    return Normalizer.create(stats["mean"], stats["std"])


def _read_vq_folder(folder: Path, ema_count: float = 1.0) -> Tokenizer:
    meta = _part(folder, "vqvae")
    part = meta["vqvae"]
    cfg = ModelConfig(**part["model"])
    flat = _load_tensors(folder / part["file"])
    if "codebook" not in flat:
        raise DataError(f"{folder / part['file']}: no codebook tensor")
    tree = unflatten({k: v for k, v in flat.items() if k != "codebook"})
    converted = {"params": tree.get("params", {}), "codebook_raw": flat["codebook"]}
    variables = vq_variables(converted, ema_count)
    vq = _tokenizer(cfg, variables, _read_normalizer(folder, meta), part)
    _check_tree(variables["params"], _vq_param_shapes(vq.model, cfg), folder / part["file"])
    return vq


def _read_gpt_folder(folder: Path) -> Generator:
    meta = _part(folder, "transformer")
    part = meta["transformer"]
    cfg = gpt_lib.GPTConfig(**part["model"])
    model = gpt_lib.build_model(cfg)
    params = jax.tree.map(
        lambda a: jnp.asarray(a, jnp.float32), unflatten(_load_tensors(folder / part["file"]))
    )
    _check_tree(params, gpt_lib.param_shapes(model), folder / part["file"])
    return Generator(model, params, cfg, part)


def _vq_param_shapes(model, cfg: ModelConfig) -> dict:
    x = jnp.zeros((1, 4 * model.downsampling, cfg.input_dim), jnp.float32)
    return jax.eval_shape(lambda: model.init({"params": jax.random.key(0)}, x))["params"]


def flat_shapes(tree: dict) -> dict[str, tuple[int, ...]]:
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {"/".join(str(k.key) for k in path): tuple(v.shape) for path, v in leaves}


def _check_tree(params: dict, abstract: dict, where: Path) -> None:
    """The stored tensors name and shape exactly the model's params (else list what differs)."""
    got = {k: np.broadcast_to(np.float32(0), s) for k, s in flat_shapes(params).items()}
    check_state_dict(got, flat_shapes(abstract), str(where))


def normalizer_from_meta(meta_dir: Path, dim: int) -> Normalizer:
    """T2M-GPT's meta mean.npy/std.npy (the evaluator download) as a Normalizer, checked."""
    mean, std = load_meta_stats(meta_dir)
    if mean.shape != (dim,) or std.shape != (dim,):
        raise DataError(f"{meta_dir}: mean/std shapes {mean.shape}/{std.shape}, expected ({dim},)")
    if not np.all(std > 0):
        raise DataError(f"{meta_dir}: std.npy has non-positive entries")
    return Normalizer.create(mean, std)


def _check_inputs(vq, trans, evaluator, glove, meta) -> None:
    problems = []
    if vq is None and trans is None and evaluator is None and meta is None:
        problems.append("nothing to import: give --vq, --trans, --evaluator and/or --meta")
    for flag, p in (("--vq", vq), ("--trans", trans), ("--evaluator", evaluator)):
        if p is not None and not Path(p).is_file():
            problems.append(f"{flag} {p}: file not found")
    if evaluator is not None and glove is None:
        problems.append(
            "--evaluator needs --glove GLOVE_DIR "
            "(our_vab_data.npy, our_vab_words.pkl, our_vab_idx.pkl)"
        )
    if glove is not None and not Path(glove).is_dir():
        problems.append(f"--glove {glove}: folder not found")
    if meta is not None:
        for name in ("mean.npy", "std.npy"):
            if not (Path(meta) / name).is_file() and not (Path(meta) / name.capitalize()).is_file():
                problems.append(f"--meta {meta}: no {name}")
    if problems:
        raise DataError("cannot import the T2M-GPT weights:\n  " + "\n  ".join(problems))


def convert(
    out: str | Path,
    *,
    vq: str | Path | None = None,
    trans: str | Path | None = None,
    evaluator: str | Path | None = None,
    glove: str | Path | None = None,
    meta: str | Path | None = None,
    n_head: int | None = None,
) -> dict:
    """Convert the given T2M-GPT files into the folder `out`; returns the manifest.

    Every input is read and checked before anything is written; each file is written atomically
    and the manifest last. Parts already in `out` and not given again are kept.
    """
    _check_inputs(vq, trans, evaluator, glove, meta)
    out = Path(out)
    old = read_manifest(out) if is_converted_folder(out) else {}
    manifest = {
        k: old.get(k) for k in ("vqvae", "transformer", "normalizer", "evaluator") if old.get(k)
    }
    writes = []
    if vq is not None:
        vq = Path(vq)
        sd = load_state_dict(vq, VQ_KEY)
        converted, cfg = convert_vq_state_dict(sd, str(vq))
        tensors = {
            **flatten({"params": converted["params"]}),
            "codebook": converted["codebook_raw"],
        }
        writes.append((VQ_FILE, tensors, "vqvae"))
        manifest["vqvae"] = {
            "file": VQ_FILE,
            "model": dataclasses.asdict(cfg),
            "source": _source(vq, VQ_KEY, len(sd)),
            "assumed": {"dilation_growth": cfg.dilation_growth, "activation": cfg.activation},
            "codebook_seed": (
                "codewords = codebook, ema_count = 1, ema_sum = codewords, initialized"
            ),
        }
    if trans is not None:
        trans = Path(trans)
        sd = load_state_dict(trans, GPT_KEY)
        params, cfg = convert_gpt_state_dict(sd, str(trans), n_head=n_head)
        writes.append((GPT_FILE, flatten(params), "transformer"))
        manifest["transformer"] = {
            "file": GPT_FILE,
            "model": dataclasses.asdict(cfg),
            "source": _source(trans, GPT_KEY, len(sd)),
            "assumed": {"n_head": "given" if n_head else "embed_dim // 64", "dropout": cfg.dropout},
            "dropped": sorted(gpt_dropped(cfg)),
        }
    if meta is not None:
        dim = manifest["vqvae"]["model"]["input_dim"] if manifest.get("vqvae") else 263
        norm = normalizer_from_meta(Path(meta), dim)
        writes.append(
            (
                NORMALIZER_FILE,
                {"mean": np.asarray(norm.mean), "std": np.asarray(norm.std)},
                "normalizer",
            )
        )
        manifest["normalizer"] = {
            "file": NORMALIZER_FILE,
            "source": Path(meta).name,
            "kind": "T2M-GPT meta mean/std (evaluator-scaled std, used as they are)",
        }
    out.mkdir(parents=True, exist_ok=True)
    if evaluator is not None:
        from bmocap_jax.interop.t2m_evaluator import convert_official

        convert_official(evaluator, out / EVALUATOR_DIR, glove, meta)
        manifest["evaluator"] = {"folder": EVALUATOR_DIR, "source": Path(evaluator).name}
    for name, tensors, part in writes:
        _save_tensors(out / name, tensors, part)
    fileio.write_json(out / MANIFEST, {"format": FORMAT, "version": VERSION, **manifest})
    return read_manifest(out)


# --------------------------------------------------------------------------------------------
# Export: models trained here -> T2M-GPT's own torch layout (the inverse of the conversion)

EXPORT_FORMAT = "bmocap-t2mgpt-export"
EXPORT_VERSION = 1
EXPORT_VQ_FILE = "vqvae.pth"  # torch.save({'net': state_dict})
EXPORT_GPT_FILE = "trans.pth"  # torch.save({'trans': state_dict})
EXPORT_CONFIG = "config.json"
EXPORT_MEAN, EXPORT_STD = "mean.npy", "std.npy"
# T2M-GPT's module holds a learned table its forward never reads; it is written as zeros.
POS_EMBEDDING_FILL = "zeros"
_DATANAME = {263: "t2m", 251: "kit"}  # T2M-GPT picks its input width from args.dataname


def _import_torch_for_export():
    try:
        import torch  # noqa: PLC0415 - optional dependency, imported on use
    except ImportError as exc:
        raise DataError(
            "writing T2M-GPT's .pth files needs PyTorch: pip install 'bmocap_jax[torch]'"
        ) from exc
    return torch


def _leaf(tree: Mapping, path: tuple[str, ...]) -> Any:
    node: Any = tree
    for p in path:
        if not isinstance(node, Mapping) or p not in node:
            return None
        node = node[p]
    return node


def _leaf_paths(tree: Mapping, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = []
    for k, v in tree.items():
        out += _leaf_paths(v, prefix + (k,)) if isinstance(v, Mapping) else [prefix + (k,)]
    return out


def _export_map(tree: Mapping, name_map: NameMap, where: str) -> dict[str, np.ndarray]:
    """Flax variables -> torch-named float32 arrays in torch shapes; every parameter must map.

    `_convert_tensor`'s kinds are their own inverses: (k, in, out) -> (out, in, k), (in, out) ->
    (out, in)."""
    out: dict[str, np.ndarray] = {}
    problems = []
    for name, (path, shape, kind) in name_map.items():
        leaf = _leaf(tree, path)
        if leaf is None:
            problems.append(f"missing {'/'.join(path)} (for {name})")
            continue
        a = np.ascontiguousarray(_convert_tensor(np.asarray(leaf), kind))
        if a.shape != shape:
            problems.append(f"{'/'.join(path)} {tuple(np.shape(leaf))} -> {name} {a.shape}, "
                            f"T2M-GPT expects {shape}")
        out[name] = a
    mapped = {path for path, _, _ in name_map.values()}
    extra = [p for p in _leaf_paths(tree) if p[0] == "params" and p not in mapped]
    if extra:
        problems.append("parameters with no T2M-GPT counterpart: "
                        + ", ".join("/".join(p) for p in extra[:10])
                        + (" ..." if len(extra) > 10 else ""))
    if problems:
        raise DataError(f"{where}: cannot be written in T2M-GPT's layout:\n  "
                        + "\n  ".join(problems[:20]))
    return out


def export_vq_state_dict(tokenizer: Tokenizer) -> dict[str, np.ndarray]:
    """A `Tokenizer` -> T2M-GPT's VQ state dict (`HumanVQVAE.state_dict()` names, torch shapes,
    float32 numpy): the inverse of `convert_vq_state_dict`. Only the codewords of the codebook
    collection are exported (T2M-GPT keeps its EMA state out of the state dict)."""
    cfg = tokenizer.config.model
    quantizer = _leaf(tokenizer.variables, ("codebook", "quantizer"))
    if isinstance(quantizer, Mapping) and "initialized" in quantizer and not bool(
        np.asarray(quantizer["initialized"])
    ):
        raise DataError("the tokenizer's codebook was never initialised (no training step ran): "
                        "nothing meaningful to export")
    sd = _export_map(tokenizer.variables, vq_name_map(cfg), "tokenizer")
    check_state_dict(sd, vq_expected_shapes(cfg), "exported VQ state dict")
    return sd


def export_gpt_state_dict(generator: Generator) -> dict[str, np.ndarray]:
    """A `Generator` -> T2M-GPT's transformer state dict (`Text2Motion_Transformer` names and
    order, torch shapes, float32 numpy), with the entries its module has and the Flax model does
    not: `trans_base.pos_embedding.weight` (zeros: never used by T2M-GPT's forward), every
    `attn.mask` (the causal tril (1, 1, block, block)) and `trans_base.pos_embed.embed` (the fixed
    sinusoid (block, 1, E)), so `load_state_dict(strict=True)` accepts it."""
    cfg = generator.config
    mapped = _export_map({"params": generator.params}, gpt_name_map(cfg), "generator")
    b, e = cfg.block_size, cfg.embed_dim
    tril = np.tril(np.ones((b, b), np.float32))[None, None]
    sinusoid = np.ascontiguousarray(gpt_lib.sinusoid_table(b, e)[:, None, :])
    sd: dict[str, np.ndarray] = {}
    for name, a in mapped.items():  # torch's order: own params, own buffers, then children
        if name.startswith("trans_head.") and "trans_base.pos_embed.embed" not in sd:
            sd["trans_base.pos_embed.embed"] = sinusoid
        if name.endswith(".attn.key.weight"):
            sd[name.removesuffix("key.weight") + "mask"] = tril.copy()
        sd[name] = a
        if name == "trans_base.cond_emb.bias":
            sd["trans_base.pos_embedding.weight"] = np.zeros((b, e), np.float32)
    check_state_dict(sd, gpt_expected_shapes(cfg), "exported transformer state dict")
    return sd


def export_config(tokenizer: Tokenizer, generator: Generator | None = None) -> dict:
    """The constructor arguments T2M-GPT needs (config.json, without the file hashes).

    `vqvae`: `HumanVQVAE(args, **vqvae)`; `vqvae_args`: the fields of `args` it reads;
    `transformer`: `Text2Motion_Transformer(**transformer)`; `flags`: the same as T2M-GPT
    command-line options (train_t2m_trans.py, GPT_eval_multi.py, VQ_eval.py)."""
    m = tokenizer.config.model
    mu = float(getattr(getattr(tokenizer.config, "quantizer", None), "mu", 0.99))
    vq = {
        "nb_code": m.num_codes,
        "code_dim": m.code_dim,
        "output_emb_width": m.code_dim,  # the encoder's output is the quantizer's input
        "down_t": m.down_t,
        "stride_t": m.stride_t,
        "width": m.width,
        "depth": m.depth,
        "dilation_growth_rate": m.dilation_growth,
        "activation": m.activation,
        "norm": None,
    }
    vq_args = {"dataname": _DATANAME.get(m.input_dim), "quantizer": "ema_reset", "mu": mu}
    notes = []
    if vq_args["dataname"] is None:
        notes.append(f"input_dim {m.input_dim}: T2M-GPT's code builds 263 (t2m) or 251 (kit) "
                     "inputs only; the state dict holds this width")
    flags = [("--dataname", vq_args["dataname"] or "t2m"), ("--nb-code", m.num_codes),
             ("--code-dim", m.code_dim), ("--output-emb-width", m.code_dim),
             ("--down-t", m.down_t), ("--stride-t", m.stride_t), ("--width", m.width),
             ("--depth", m.depth), ("--dilation-growth-rate", m.dilation_growth),
             ("--vq-act", m.activation), ("--quantizer", "ema_reset"), ("--mu", mu)]
    out: dict[str, Any] = {
        "format": EXPORT_FORMAT,
        "version": EXPORT_VERSION,
        "input_dim": m.input_dim,
        "vqvae": vq,
        "vqvae_args": vq_args,
    }
    if generator is not None:
        g = generator.config
        out["transformer"] = {
            "num_vq": g.num_codes,
            "embed_dim": g.embed_dim,
            "clip_dim": g.clip_dim,
            "block_size": g.block_size,
            "num_layers": g.num_layers,
            "n_head": g.n_head,
            "drop_out_rate": g.dropout,
            "fc_rate": g.fc_rate,
        }
        out["pos_embedding"] = (
            f"trans_base.pos_embedding.weight is {POS_EMBEDDING_FILL} (T2M-GPT's forward never "
            "reads it); pos_embed.embed is the fixed sinusoid; attn.mask the causal tril"
        )
        flags += [("--block-size", g.block_size), ("--embed-dim-gpt", g.embed_dim),
                  ("--clip-dim", g.clip_dim), ("--num-layers", g.num_layers),
                  ("--n-head-gpt", g.n_head), ("--ff-rate", g.fc_rate),
                  ("--drop-out-rate", g.dropout)]
    out["flags"] = " ".join(f"{k} {v}" for k, v in flags)
    if notes:
        out["notes"] = notes
    return out


def _check_export_inputs(tokenizer: Tokenizer, generator: Generator | None) -> Normalizer:
    if tokenizer.normalizer is None:
        raise DataError(
            "the tokenizer has no normalisation statistics: T2M-GPT needs the mean.npy/std.npy it "
            "was trained with (for converted T2M-GPT weights: import them with --meta)"
        )
    dim = tokenizer.config.model.input_dim
    mean = np.asarray(tokenizer.normalizer.mean, np.float32)
    std = np.asarray(tokenizer.normalizer.std, np.float32)
    if mean.shape != (dim,) or std.shape != (dim,):
        raise DataError(f"the tokenizer's normaliser has shapes {mean.shape}/{std.shape}, "
                        f"expected ({dim},)")
    if generator is not None and generator.config.num_codes != tokenizer.config.model.num_codes:
        raise ConfigError(
            f"the generator predicts {generator.config.num_codes} codes and the tokenizer has "
            f"{tokenizer.config.model.num_codes}: they were not trained together"
        )
    return Normalizer(jnp.asarray(mean), jnp.asarray(std))


def _torch_save(torch, path: Path, key: str, sd: dict[str, np.ndarray]) -> None:
    tensors = {}
    for k, v in sd.items():
        a = np.ascontiguousarray(v, np.float32)
        tensors[k] = torch.from_numpy(a if a.flags.writeable else a.copy())
    with fileio.atomic_path(path) as tmp:
        torch.save({key: tensors}, str(tmp))


def _read_export_config(folder: Path) -> dict | None:
    path = folder / EXPORT_CONFIG
    if not path.is_file():
        return None
    try:
        cfg = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return cfg if isinstance(cfg, dict) and cfg.get("format") == EXPORT_FORMAT else None


def export(out: str | Path, tokenizer: Tokenizer, generator: Generator | None = None, *,
           sources: dict | None = None) -> dict:
    """Write T2M-GPT's torch layout into the folder `out`; returns config.json's content.

    `out/vqvae.pth` ({'net': sd}), `out/trans.pth` ({'trans': sd}, with a generator),
    `out/mean.npy`, `out/std.npy` (the tokenizer's normalisation, as T2M-GPT's meta folder holds
    them) and `out/config.json` (`export_config` + each file's sha256). Everything is converted
    and checked before anything is written; each file is written atomically; config.json is
    removed first and written last, so a folder with a config.json is complete. Other files in
    `out` are kept (a trans.pth of an earlier export without a generator now is removed).
    `sources` (where the models came from) is stored in config.json as it is.
    """
    norm = _check_export_inputs(tokenizer, generator)
    torch = _import_torch_for_export()
    vq_sd = export_vq_state_dict(tokenizer)
    gpt_sd = None if generator is None else export_gpt_state_dict(generator)
    config = export_config(tokenizer, generator)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: exists and is not a folder")
    old = _read_export_config(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / EXPORT_CONFIG).unlink(missing_ok=True)
    _torch_save(torch, out / EXPORT_VQ_FILE, VQ_KEY, vq_sd)
    files = {EXPORT_VQ_FILE: {"key": VQ_KEY, "entries": len(vq_sd)}}
    if gpt_sd is not None:
        _torch_save(torch, out / EXPORT_GPT_FILE, GPT_KEY, gpt_sd)
        files[EXPORT_GPT_FILE] = {"key": GPT_KEY, "entries": len(gpt_sd)}
    elif old is not None and EXPORT_GPT_FILE in old.get("files", {}):
        (out / EXPORT_GPT_FILE).unlink(missing_ok=True)  # stale: from an earlier export
    fileio.save_npy(out / EXPORT_MEAN, np.asarray(norm.mean, np.float32))
    fileio.save_npy(out / EXPORT_STD, np.asarray(norm.std, np.float32))
    files[EXPORT_MEAN] = {"shape": list(norm.mean.shape)}
    files[EXPORT_STD] = {"shape": list(norm.std.shape)}
    for name, info in files.items():
        info["sha256"] = fileio.file_sha256(out / name)
    config["files"] = files
    if sources:
        config["sources"] = sources
    fileio.write_json(out / EXPORT_CONFIG, config)
    return config


def is_export_folder(path: str | Path) -> bool:
    return Path(path).is_dir() and _read_export_config(Path(path)) is not None


def load_export(folder: str | Path) -> tuple[Tokenizer, Generator | None]:
    """An exported folder back as (Tokenizer with its normaliser, Generator or None); the
    activation, dilation growth and head count come from config.json (reading needs torch)."""
    folder = Path(folder)
    config = _read_export_config(folder)
    if config is None:
        raise DataError(f"{folder}: no {EXPORT_CONFIG} of format {EXPORT_FORMAT} "
                        "(write one with `bmocap export-t2mgpt`)")
    vq = config["vqvae"]
    tok = load_vqvae(folder / EXPORT_VQ_FILE, meta=folder,
                     dilation_growth=int(vq["dilation_growth_rate"]), activation=vq["activation"])
    gen = None
    if "transformer" in config:
        t = config["transformer"]
        gen = load_transformer(folder / EXPORT_GPT_FILE, n_head=int(t["n_head"]))
        cfg = dataclasses.replace(gen.config, dropout=float(t.get("drop_out_rate", 0.1)))
        gen = Generator(gpt_lib.build_model(cfg), gen.params, cfg, gen.meta)
    return tok, gen
