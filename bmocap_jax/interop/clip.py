"""CLIP text-tower weights -> `generator.text.TextEncoder` (`load_clip`): OpenAI's ViT-B-32.pt
TorchScript archive, an open_clip state_dict file or a safetensors file. Sizes are inferred from
the shapes, names and shapes checked; captions are tokenised with open_clip's BPE tokenizer
(`ClipTokenizer`). Needs the optional extra: pip install 'bmocap_jax[clip]'. See docs/generator.md.
"""

from __future__ import annotations

import importlib.util
import re
import sys
import warnings
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bmocap_jax import fileio
from bmocap_jax.errors import DataError
from bmocap_jax.generator.text import CLIPTextConfig, TextEncoder
from bmocap_jax.interop.torch_checkpoint import (
    _import_torch,
    check_state_dict,
    load_torch_file,
    to_numpy_tree,
)

EXTRA = "pip install 'bmocap_jax[clip]'"
WEIGHTS_HELP = (
    "get OpenAI's CLIP ViT-B/32 weights, ViT-B-32.pt (the TorchScript file OpenAI's `clip` "
    "package downloads to ~/.cache/clip/ViT-B-32.pt), or an open_clip ViT-B-32-quickgelu "
    "state_dict (torch.save(model.state_dict(), PATH)), and pass its path with --clip PATH; "
    "without CLIP weights use the offline encoder: --encoder hashed"
)
# Entries of CLIP checkpoints that are not part of the text tower.
IGNORED_PREFIXES = ("visual.",)
IGNORED_KEYS = frozenset(
    {"logit_scale", "logit_bias", "input_resolution", "context_length", "vocab_size", "attn_mask"}
)
HEAD_WIDTH = 64  # OpenAI's rule: heads = width // 64 (8 heads for ViT-B/32's width 512)
_BLOCK = re.compile(r"transformer\.resblocks\.(\d+)\.")


def missing_weights_message(path: str | Path | None) -> str:
    where = "no CLIP weights given" if path is None else f"{path}: CLIP weights not found"
    return f"{where}; {WEIGHTS_HELP}"


# --------------------------------------------------------------------------------------------
# open_clip (tokenizer), imported on use


def _let_torchvision_import_without_ops(torch) -> None:
    """PyPI's torchvision wheels are CUDA builds: beside the CPU torch their compiled ops cannot
    load, and torchvision 0.28 then fails at import on two unconditional fake-kernel registrations
    (`torchvision::nms`, `qnms`). Declaring those two schemas lets it import (open_clip imports it
    for image transforms we never use); torchvision's detection ops stay unusable. Nothing is done
    when its ops load."""
    if "torchvision" in sys.modules:
        return
    spec = importlib.util.find_spec("torchvision")
    if spec is None or not spec.submodule_search_locations:
        return
    libs = sorted(Path(list(spec.submodule_search_locations)[0]).glob("_C.*"))
    if not libs:
        return
    try:
        torch.ops.load_library(str(libs[0]))
        return
    except (OSError, RuntimeError):
        pass
    for name in ("nms", "qnms"):
        try:
            torch.library.define(
                f"torchvision::{name}",
                "(Tensor dets, Tensor scores, float iou_threshold) -> Tensor",
            )
        except RuntimeError:  # already declared
            pass


def import_open_clip():
    """The `open_clip` module; a DataError naming the extra when it (or torch) is missing."""
    try:
        import torch  # noqa: PLC0415 - optional dependency
    except ImportError as exc:
        raise DataError(f"the CLIP text encoder needs PyTorch and open_clip: {EXTRA}") from exc
    _let_torchvision_import_without_ops(torch)
    try:
        import open_clip  # noqa: PLC0415 - optional dependency
    except ImportError as exc:
        raise DataError(
            f"the CLIP text encoder tokenises with open_clip, which is not installed: {EXTRA} "
            f"({type(exc).__name__}: {exc})"
        ) from exc
    return open_clip


class ClipTokenizer:
    """Captions -> (N, context_length) int32 ids with open_clip's CLIP BPE tokenizer.

    Each row is [SOT] + BPE(caption) + [EOT], zero-padded. A longer caption is truncated to
    context_length tokens with EOT kept as the last one (open_clip's and OpenAI's
    `tokenize(truncate=True)`, which T2M-GPT uses). A caption that is not a str, is empty after
    stripping, or gives no BPE token raises DataError naming its index.
    """

    def __init__(self, context_length: int = 77):
        open_clip = import_open_clip()
        self._tok = open_clip.SimpleTokenizer(context_length=context_length)
        self.context_length = context_length
        self.sot, self.eot = self._tok.sot_token_id, self._tok.eot_token_id
        self.vocab_size = int(self._tok.vocab_size)

    def bpe(self, text, index: int = 0) -> list[int]:
        """The caption's BPE ids (no SOT/EOT, not truncated), after the checks."""
        if not isinstance(text, str):
            raise DataError(f"caption {index}: expected a str, got {type(text).__name__}")
        if not text.strip():
            raise DataError(f"caption {index}: empty caption {text!r}")
        ids = self._tok.encode(text)
        if not ids:
            raise DataError(f"caption {index}: {text!r} gives no CLIP token")
        return ids

    def __call__(self, texts: Sequence[str]) -> np.ndarray:
        if isinstance(texts, str):
            raise TypeError("the tokenizer takes a list of captions, not one str")
        out = np.zeros((len(texts), self.context_length), np.int32)
        for i, text in enumerate(texts):
            row = [self.sot, *self.bpe(text, i), self.eot]
            if len(row) > self.context_length:
                row = row[: self.context_length - 1] + [self.eot]
            out[i, : len(row)] = row
        return out

    def truncated(self, texts: Sequence[str]) -> list[int]:
        """Indices of the captions longer than context_length tokens (SOT and EOT included)."""
        return [i for i, t in enumerate(texts) if len(self.bpe(t, i)) + 2 > self.context_length]


# --------------------------------------------------------------------------------------------
# Reading, checking, converting


def _is_torchscript(path: Path) -> bool:
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as z:
        return any(n.split("/")[-1] == "constants.pkl" for n in z.namelist())


def _load_torchscript(path: Path) -> dict[str, np.ndarray]:
    torch = _import_torch()
    try:
        with warnings.catch_warnings():  # torch 2.13 deprecates TorchScript; OpenAI ships it
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(str(path), map_location="cpu")
    except Exception as exc:  # noqa: BLE001
        raise DataError(
            f"{path}: not a readable TorchScript archive ({type(exc).__name__}: {exc})"
        ) from exc
    return dict(module.state_dict())


def read_clip_state(path: str | Path) -> dict[str, np.ndarray]:
    """Every array of a CLIP checkpoint, float32 (fp16 archives are widened), names as torch's.

    Reads OpenAI's TorchScript archive (torch.jit.load), a torch.save'd state dict (also one
    wrapped as {'state_dict': ...} with 'module.' prefixes, as open_clip's training saves), or a
    .safetensors file.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(missing_weights_message(path))
    if path.suffix == ".safetensors":
        state = fileio.load_tensors(path, "CLIP text encoder")
    else:
        obj = _load_torchscript(path) if _is_torchscript(path) else load_torch_file(path)
        if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
            obj = obj["state_dict"]
        if not isinstance(obj, dict):
            raise DataError(f"{path}: expected a CLIP state dict, found {type(obj).__name__}")
        state = {k: v for k, v in to_numpy_tree(dict(obj)).items() if isinstance(v, np.ndarray)}
    if state and all(k.startswith("module.") for k in state):
        state = {k[len("module.") :]: v for k, v in state.items()}
    return state


def text_tower_state(state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The entries of the text tower: visual.* and the non-weights (logit_scale, ...) dropped."""
    return {
        k: v
        for k, v in state.items()
        if not k.startswith(IGNORED_PREFIXES) and k not in IGNORED_KEYS
    }


def infer_config(state: dict[str, np.ndarray], heads: int | None = None) -> CLIPTextConfig:
    """Sizes from the shapes (ViT-B/32's where an entry is missing; the check then lists it)."""
    d = CLIPTextConfig()

    def dim(name: str, axis: int, default: int) -> int:
        v = state.get(name)
        return int(v.shape[axis]) if v is not None and v.ndim > axis else default

    vocab = dim("token_embedding.weight", 0, d.vocab_size)
    width = dim("token_embedding.weight", 1, d.width)
    blocks = {int(m.group(1)) for k in state if (m := _BLOCK.match(k))}
    heads = heads if heads is not None else max(1, width // HEAD_WIDTH)
    if width % heads:
        raise DataError(f"text width {width} is not divisible by {heads} heads")
    return CLIPTextConfig(
        vocab_size=vocab,
        context_length=dim("positional_embedding", 0, d.context_length),
        width=width,
        layers=max(blocks) + 1 if blocks else d.layers,
        heads=heads,
        mlp_width=dim("transformer.resblocks.0.mlp.c_fc.weight", 0, d.mlp_width),
        embed_dim=dim("text_projection", 1, d.embed_dim),
    )


def expected_shapes(c: CLIPTextConfig) -> dict[str, tuple[int, ...]]:
    """Every torch name of the text tower with its shape."""
    w, m = c.width, c.mlp_width
    out = {
        "token_embedding.weight": (c.vocab_size, w),
        "positional_embedding": (c.context_length, w),
        "ln_final.weight": (w,),
        "ln_final.bias": (w,),
        "text_projection": (w, c.embed_dim),
    }
    for i in range(c.layers):
        p = f"transformer.resblocks.{i}."
        out.update({
            p + "ln_1.weight": (w,), p + "ln_1.bias": (w,),
            p + "attn.in_proj_weight": (3 * w, w), p + "attn.in_proj_bias": (3 * w,),
            p + "attn.out_proj.weight": (w, w), p + "attn.out_proj.bias": (w,),
            p + "ln_2.weight": (w,), p + "ln_2.bias": (w,),
            p + "mlp.c_fc.weight": (m, w), p + "mlp.c_fc.bias": (m,),
            p + "mlp.c_proj.weight": (w, m), p + "mlp.c_proj.bias": (w,),
        })  # fmt: skip
    return out


def convert(state: dict[str, np.ndarray], c: CLIPTextConfig) -> dict:
    """Checked torch text-tower names -> the Flax params of `generator.text.CLIPTextTower`."""
    f32 = lambda name: np.ascontiguousarray(state[name], np.float32)
    ln = lambda p: {"scale": f32(p + ".weight"), "bias": f32(p + ".bias")}
    dense = lambda p: {
        "kernel": np.ascontiguousarray(f32(p + ".weight").T),
        "bias": f32(p + ".bias"),
    }
    params = {
        "token_embedding": {"embedding": f32("token_embedding.weight")},
        "positional_embedding": f32("positional_embedding"),
        "ln_final": ln("ln_final"),
        "text_projection": f32("text_projection"),
    }
    for i in range(c.layers):
        p = f"transformer.resblocks.{i}"
        params[f"resblocks_{i}"] = {
            "ln_1": ln(p + ".ln_1"),
            "ln_2": ln(p + ".ln_2"),
            "attn": {
                "in_proj": {
                    "kernel": np.ascontiguousarray(f32(p + ".attn.in_proj_weight").T),
                    "bias": f32(p + ".attn.in_proj_bias"),
                },
                "out_proj": dense(p + ".attn.out_proj"),
            },
            "mlp": {"c_fc": dense(p + ".mlp.c_fc"), "c_proj": dense(p + ".mlp.c_proj")},
        }
    return params


def load_clip(path: str | Path, batch_size: int = 32, heads: int | None = None) -> TextEncoder:
    """A CLIP checkpoint -> `TextEncoder` (QuickGELU tower, OpenAI's architecture).

    `heads` defaults to width // 64 (OpenAI's rule). The encoder's fingerprint is the file's
    sha256. Names and shapes are checked first: missing, unexpected and mis-shaped entries are
    listed in one DataError.
    """
    path = Path(path)
    state = text_tower_state(read_clip_state(path))
    config = infer_config(state, heads)
    check_state_dict(state, expected_shapes(config), f"{path} (CLIP text tower)")
    tokenizer = ClipTokenizer(config.context_length)
    if tokenizer.vocab_size != config.vocab_size:
        raise DataError(
            f"{path}: token_embedding has {config.vocab_size} rows but CLIP's BPE tokenizer has "
            f"{tokenizer.vocab_size} ids"
        )
    fmt = (
        "safetensors"
        if path.suffix == ".safetensors"
        else ("torchscript" if _is_torchscript(path) else "state_dict")
    )
    return TextEncoder(
        params=convert(state, config),
        config=config,
        tokenizer=tokenizer,
        batch_size=batch_size,
        name=f"clip:{path.name}",
        fingerprint=fileio.file_sha256(path),
        meta={"source": str(path), "format": fmt, "activation": "quick_gelu"},
    )
