"""Generic machinery for the frozen-dataclass configs: overrides, (de)serialisation, diffs,
and loading a preset by name or a config from an experiment file.

    cfg = load_config("cpu_small", PRESETS)                 # a preset
    cfg = load_config("experiments/tokenizer_k4096.py", PRESETS)   # a file defining get_config()
    cfg = apply_overrides(cfg, ["model.num_codes=4096", "optim.lr=1e-4"])
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from bmocap_jax.errors import ConfigError


def _base_type(annotation):
    """int/float/str/bool/tuple/dataclass for a field annotation (Optional unwrapped)."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return _base_type(args[0]) if args else str
    if origin in (tuple, list):
        return tuple
    return annotation


def parse_value(text: str, annotation, where: str):
    """Parse a command-line value by the field's type."""
    kind = _base_type(annotation)
    if (
        kind is type(None)
        or text.lower() in ("none", "null")
        and typing.get_origin(annotation) in (typing.Union, types.UnionType)
    ):
        return None
    if kind is bool:
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{where}: expected true/false, got {text!r}")
    if kind is int:
        try:
            value = float(text)
        except ValueError as exc:
            raise ConfigError(f"{where}: expected an integer, got {text!r}") from exc
        if not value.is_integer():
            raise ConfigError(f"{where}: expected an integer, got {text!r}")
        return int(value)
    if kind is float:
        try:
            return float(text)
        except ValueError as exc:
            raise ConfigError(f"{where}: expected a number, got {text!r}") from exc
    if kind is tuple:
        if text.strip().startswith("["):
            try:
                return tuple(json.loads(text))
            except json.JSONDecodeError as exc:
                raise ConfigError(f"{where}: expected a JSON list, got {text!r}") from exc
        items = [t.strip() for t in text.split(",") if t.strip()]
        args = typing.get_args(annotation)
        item_type = args[0] if args else str
        return tuple(parse_value(t, item_type, where) for t in items)
    if kind is str:
        return text
    raise ConfigError(f"{where}: cannot set a field of type {annotation!r} from the command line")


def apply_overrides(config, overrides: Sequence[str]):
    """Return `config` with each 'a.b=value' applied; unknown keys are errors."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value")
        key, text = item.split("=", 1)
        config = _set(config, key.strip().split("."), text.strip(), key.strip())
    return config


def _set(obj, path: list[str], text: str, full_key: str):
    if not dataclasses.is_dataclass(obj):
        raise ConfigError(f"--set {full_key}: {'.'.join(path)} is not a config section")
    names = [f.name for f in dataclasses.fields(obj)]
    name = path[0]
    if name not in names:
        raise ConfigError(f"--set {full_key}: unknown field {name!r} (fields: {', '.join(names)})")
    current = getattr(obj, name)
    if len(path) > 1:
        return dataclasses.replace(obj, **{name: _set(current, path[1:], text, full_key)})
    if dataclasses.is_dataclass(current):
        raise ConfigError(f"--set {full_key}: {name!r} is a section; set one of its fields")
    hints = typing.get_type_hints(type(obj))
    return dataclasses.replace(obj, **{name: parse_value(text, hints[name], f"--set {full_key}")})


def to_dict(config) -> dict:
    """Plain JSON-able dict (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def from_dict(cls, data: Mapping[str, Any], where: str = "config"):
    """Rebuild dataclass `cls` from `to_dict` output; unknown keys are errors, missing keep
    defaults."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown fields {unknown} for {cls.__name__}")
    kwargs = {}
    for name, value in data.items():
        kind = _base_type(hints[name])
        if dataclasses.is_dataclass(kind):
            kwargs[name] = from_dict(kind, value, f"{where}.{name}")
        elif kind is tuple and value is not None:
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def diff(a: Mapping, b: Mapping, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two config dicts."""
    out = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        name = f"{prefix}{key}"
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out.extend(diff(va, vb, name + "."))
        elif va != vb:
            out.append(f"{name}: {va!r} != {vb!r}")
    return out


def check_same_model(
    saved: Mapping, config, where: str, sections: Sequence[str] = ("model",)
) -> None:
    """Raise if the config sections that define a model differ between a saved run and `config`."""
    now = to_dict(config)
    problems = [d for s in sections for d in diff({s: saved.get(s, {})}, {s: now[s]})]
    if problems:
        raise ConfigError(
            f"{where}: the saved model config differs from the requested one: "
            + "; ".join(problems)
        )


def load_config(name_or_path: str, presets: Mapping[str, Any]):
    """A preset by name, or `get_config()` of a Python file (an experiment)."""
    if name_or_path in presets:
        return presets[name_or_path]
    path = Path(name_or_path)
    if path.suffix == ".py":
        if not path.is_file():
            raise ConfigError(f"config file {path} not found")
        spec = importlib.util.spec_from_file_location(f"bmocap_config_{path.stem}", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        if not hasattr(module, "get_config"):
            raise ConfigError(f"{path} defines no get_config()")
        return module.get_config()
    raise ConfigError(
        f"unknown config {name_or_path!r}: use one of {', '.join(presets)} or a .py file"
    )
