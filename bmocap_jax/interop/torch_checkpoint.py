"""Read PyTorch checkpoint files into nested dicts of numpy arrays (torch imported lazily), and
the helpers the converters share: flat tensor names, file hashes, the official meta statistics.

torch is an optional extra (`pip install bmocap_jax[torch]`); nothing else in the project needs
it once weights are converted to the torch-free format (safetensors + JSON).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from bmocap_jax.errors import DataError


def _import_torch():
    try:
        import torch  # noqa: PLC0415 - optional dependency, imported on use
    except ImportError as exc:
        raise DataError(
            "reading .pth/.tar files needs PyTorch: pip install 'bmocap_jax[torch]' "
            "(or convert the weights once on a machine that has it: bmocap import-t2mgpt)"
        ) from exc
    return torch


def load_torch_file(path: str | Path) -> Any:
    """torch.load(path, map_location='cpu', weights_only=True), with clear errors."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: checkpoint file not found")
    torch = _import_torch()
    import argparse

    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001
        raise DataError(
            f"{path}: not a readable PyTorch checkpoint ({type(exc).__name__}: {exc})"
        ) from exc


def to_numpy_tree(obj: Any) -> Any:
    """Tensors -> float32/int numpy arrays, recursively through dicts, lists and tuples."""
    torch = _import_torch()
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu()
        if t.dtype in (torch.float16, torch.bfloat16, torch.float64):
            t = t.float()
        return t.numpy().copy()
    if isinstance(obj, dict):
        return {k: to_numpy_tree(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_numpy_tree(v) for v in obj)
    return obj


def load_state_dict(path: str | Path, key: str | None = None) -> dict[str, np.ndarray]:
    """The state dict stored under `key` (e.g. 'net', 'trans', 'text_encoder') as numpy arrays."""
    obj = load_torch_file(path)
    if key is not None:
        if not isinstance(obj, dict) or key not in obj:
            found = sorted(obj) if isinstance(obj, dict) else type(obj).__name__
            raise DataError(f"{path}: expected a dict with key {key!r}, found {found}")
        obj = obj[key]
    if not isinstance(obj, dict):
        raise DataError(f"{path}: expected a state dict, found {type(obj).__name__}")
    return {k: v for k, v in to_numpy_tree(obj).items() if isinstance(v, np.ndarray)}


def check_state_dict(
    state: dict[str, np.ndarray], expected: dict[str, tuple[int, ...]], where: str
) -> None:
    """Raise DataError listing missing, unexpected and mis-shaped names."""
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    misshaped = sorted(
        f"{k}: {tuple(state[k].shape)} != expected {tuple(expected[k])}"
        for k in set(state) & set(expected)
        if tuple(state[k].shape) != tuple(expected[k])
    )
    if missing or unexpected or misshaped:
        lines = [f"{where}: state dict does not match the expected layout"]
        if missing:
            lines.append(
                f"  missing ({len(missing)}): "
                + ", ".join(missing[:20])
                + (" ..." if len(missing) > 20 else "")
            )
        if unexpected:
            lines.append(
                f"  unexpected ({len(unexpected)}): "
                + ", ".join(unexpected[:20])
                + (" ..." if len(unexpected) > 20 else "")
            )
        if misshaped:
            lines.append(f"  mis-shaped ({len(misshaped)}): " + "; ".join(misshaped[:20]))
        raise DataError("\n".join(lines))


def flatten(tree: Mapping, prefix: str = "") -> dict[str, np.ndarray]:
    """Nested dict of arrays -> {"a/b/c": float32 array} (the names of a safetensors file)."""
    out = {}
    for k, v in tree.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, name + "/"))
        else:
            out[name] = np.ascontiguousarray(np.asarray(v, np.float32))
    return out


def unflatten(flat: Mapping[str, np.ndarray]) -> dict:
    """The inverse of `flatten`."""
    tree: dict = {}
    for name, v in flat.items():
        node = tree
        *parents, leaf = name.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    return tree


def load_meta_stats(meta_dir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """mean.npy, std.npy (or Mean.npy, Std.npy) of an official meta folder, as float32."""
    meta_dir = Path(meta_dir)
    out = []
    for name in ("mean.npy", "std.npy"):
        p = meta_dir / name
        if not p.is_file():
            p = meta_dir / name.capitalize()
        if not p.is_file():
            raise DataError(
                f"{meta_dir}: no {name} (the evaluator's meta folder, "
                "e.g. checkpoints/t2m/Comp_v6_KLD01/meta)"
            )
        out.append(np.load(p, allow_pickle=False).astype(np.float32))
    return out[0], out[1]
