"""Generic machinery for the frozen-dataclass configs: overrides, (de)serialisation, diffs,
loading a preset by name or a config from an experiment file, and the values each field allows.

    cfg = load_config("cpu_small", PRESETS)                 # a preset
    cfg = load_config("experiments/tokenizer_k4096.py", PRESETS)   # a file defining get_config()
    cfg = apply_overrides(cfg, ["model.num_codes=4096", "optim.lr=1e-4"])

A config dataclass declares what its fields allow with `@constraints(width=POSITIVE_INT, ...)`
(and `Relation`s between fields); a dataclass defined outside configs/ gets them with
`register_constraints`. `apply_overrides`, `from_dict` and `load_config` check every value (and
that each float is finite), so a bad value is a ConfigError naming the key, the value and what is
allowed, before any work starts.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import types
import typing
from collections.abc import Callable, Mapping, Sequence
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


# --------------------------------------------------------------------------------------------
# What values a field allows


@dataclasses.dataclass(frozen=True)
class Rule:
    """A test of one field's value; `allowed` completes "KEY must be ..."."""

    test: Callable[[Any], bool]
    allowed: str


@dataclasses.dataclass(frozen=True)
class Relation:
    """A test of several fields together; `allowed` names them as {field} placeholders, e.g.
    Relation(("min_window", "max_window"), lambda a, b: a <= b, "{min_window} <= {max_window}")."""

    fields: tuple[str, ...]
    test: Callable[..., bool]
    allowed: str


def at_least(n: int) -> Rule:
    return Rule(lambda v: v >= n, f"an integer >= {n}")


POSITIVE_INT = at_least(1)
NON_NEGATIVE_INT = at_least(0)
NON_NEGATIVE = Rule(lambda v: v >= 0, "a number >= 0")
POSITIVE = Rule(lambda v: v > 0, "a number > 0")
PROBABILITY = Rule(lambda v: 0 <= v <= 1, "a probability in [0, 1]")
# dropout rates and Adam's betas: 1 would drop everything / divide by zero
BELOW_ONE = Rule(lambda v: 0 <= v < 1, "a number in [0, 1)")
NON_EMPTY = Rule(lambda v: bool(str(v).strip()), "a non-empty string")


def one_of(*choices) -> Rule:
    return Rule(lambda v: v in choices, "one of " + ", ".join(map(repr, choices)))


def each(rule: Rule) -> Rule:
    return Rule(
        lambda v: all(rule.test(x) for x in v), f"a list whose items are each {rule.allowed}"
    )


_RULES: dict[str, tuple[dict[str, tuple[Rule, ...]], tuple[Relation, ...]]] = {}


def register_constraints(cls_or_name: type | str, *relations: Relation, **fields) -> None:
    """Declare what the fields of a config dataclass allow. `cls_or_name` is the class or, for a
    dataclass defined in a higher layer (configs/ must not import it), its
    'module.QualName'. Field values are a Rule or a tuple of Rules."""
    if isinstance(cls_or_name, type):
        names = {f.name for f in dataclasses.fields(cls_or_name)}
        unknown = sorted((set(fields) | {n for r in relations for n in r.fields}) - names)
        if unknown:
            raise TypeError(f"{cls_or_name.__name__} has no fields {unknown}")
        key = _class_key(cls_or_name)
    else:
        key = cls_or_name
    rules = {k: tuple(v) if isinstance(v, (tuple, list)) else (v,) for k, v in fields.items()}
    old_rules, old_relations = _RULES.get(key, ({}, ()))
    _RULES[key] = ({**old_rules, **rules}, old_relations + tuple(relations))


def constraints(*relations: Relation, **fields):
    """Class decorator form of `register_constraints` (put it above @dataclasses.dataclass)."""

    def decorate(cls):
        register_constraints(cls, *relations, **fields)
        return cls

    return decorate


def _class_key(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


@dataclasses.dataclass(frozen=True)
class Problem:
    """A value that is not allowed: the dotted keys at fault and the message."""

    keys: tuple[str, ...]
    message: str


def problems(config, prefix: str = "") -> list[Problem]:
    """Every value of `config` (nested sections included) that its class does not allow: a
    wrong type, a non-finite float or a failed Rule / Relation."""
    out: list[Problem] = []
    hints = typing.get_type_hints(type(config))
    rules, relations = _RULES.get(_class_key(type(config)), ({}, ()))
    typed_ok = set()
    for f in dataclasses.fields(config):
        key, value = prefix + f.name, getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            out += problems(value, key + ".")
            continue
        wrong = _type_problem(value, hints[f.name])
        if wrong:
            out.append(Problem((key,), f"{key} must be {wrong}, got {value!r}"))
            continue
        typed_ok.add(f.name)
        if value is None:
            continue
        for rule in rules.get(f.name, ()):
            if not rule.test(value):
                out.append(Problem((key,), f"{key} must be {rule.allowed}, got {value!r}"))
                break
    for rel in relations:
        if not set(rel.fields) <= typed_ok:
            continue
        values = [getattr(config, n) for n in rel.fields]
        if any(v is None for v in values) or rel.test(*values):
            continue
        keys = tuple(prefix + n for n in rel.fields)
        got = ", ".join(f"{k} = {v!r}" for k, v in zip(keys, values, strict=True))
        allowed = rel.allowed.format(**{n: prefix + n for n in rel.fields})
        out.append(Problem(keys, f"expected {allowed}, got {got}"))
    return out


def _type_problem(value, annotation) -> str | None:
    """What `value` should be when it does not fit `annotation` (None when it fits)."""
    optional = typing.get_origin(annotation) in (typing.Union, types.UnionType) and type(
        None
    ) in typing.get_args(annotation)
    if value is None:
        return None if optional else "set (not None)"
    kind = _base_type(annotation)
    if kind is bool:
        return None if isinstance(value, bool) else "true or false"
    if kind is int:
        return None if isinstance(value, int) and not isinstance(value, bool) else "an integer"
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return "a number"
        return None if math.isfinite(value) else "a finite number"
    if kind is str:
        return None if isinstance(value, str) else "a string"
    if kind is tuple:
        if not isinstance(value, (tuple, list)):
            return "a list"
        args = [a for a in typing.get_args(annotation) if a is not Ellipsis]
        if args:
            bad = [_type_problem(x, args[0]) for x in value]
            first = next((b for b in bad if b), None)
            return None if first is None else f"a list whose items are each {first}"
    return None


def validate(config, where: str = "config"):
    """`config` itself, if every value is allowed; else a ConfigError naming each bad key."""
    found = problems(config)
    if found:
        raise ConfigError(f"{where}: " + "; ".join(p.message for p in found))
    return config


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
    """Return `config` with each 'a.b=value' applied; unknown keys and values a field does not
    allow (`problems`) are errors naming the --set item."""
    given: dict[str, str] = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value")
        key, text = item.split("=", 1)
        config = _set(config, key.strip().split("."), text.strip(), key.strip())
        given[key.strip()] = item.strip()
    found = problems(config)
    if found:
        parts = []
        for p in found:
            items = [given[k] for k in p.keys if k in given]
            parts.append(", ".join(f"--set {i}" for i in items) + ": " + p.message if items
                         else p.message)
        raise ConfigError("; ".join(parts))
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
    value = parse_value(text, hints[name], f"--set {full_key}")
    try:
        return dataclasses.replace(obj, **{name: value})
    except ConfigError as exc:  # a dataclass that checks itself (__post_init__)
        raise ConfigError(f"--set {full_key}={text}: {exc}") from exc


def to_dict(config) -> dict:
    """Plain JSON-able dict (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def from_dict(cls, data: Mapping[str, Any], where: str = "config"):
    """Rebuild dataclass `cls` from `to_dict` output; unknown keys and values a field does not
    allow are errors, missing keys keep defaults."""
    return validate(_from_dict(cls, data, where, ""), where)


def _from_dict(cls, data, where: str, prefix: str):
    if not isinstance(data, Mapping):
        section = f" section {prefix.rstrip('.')!r}" if prefix else ""
        raise ConfigError(
            f"{where}:{section} expected a JSON object of {cls.__name__} fields, "
            f"got {type(data).__name__}"
        )
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        section = f" in section {prefix.rstrip('.')!r}" if prefix else ""
        raise ConfigError(f"{where}: unknown fields {unknown}{section} for {cls.__name__}")
    kwargs = {}
    for name, value in data.items():
        kind = _base_type(hints[name])
        if dataclasses.is_dataclass(kind):
            kwargs[name] = _from_dict(kind, value, where, f"{prefix}{name}.")
        elif kind is tuple and isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    try:
        return cls(**kwargs)
    except ConfigError as exc:  # a dataclass that checks itself (__post_init__)
        raise ConfigError(f"{where}: {exc}") from exc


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


# --------------------------------------------------------------------------------------------
# Kinds of run: which stage a saved config belongs to

_KINDS: dict[str, type] = {}
# run.json (and a generator's checkpoints) hold the stage's config under its kind's name
_WRAPPED_KINDS = ("tokenizer", "trajectory", "generator")


def register_kind(name: str, cls: type) -> None:
    """`cls` is the top-level config of the runs of kind `name` (tokenizer, trajectory, ...)."""
    _KINDS[name] = cls


def kinds() -> dict[str, type]:
    return dict(_KINDS)


def kind_of_config(config) -> str | None:
    """The kind whose top-level config class `config` (an instance or class) is."""
    cls = config if isinstance(config, type) else type(config)
    return next((name for name, c in _KINDS.items() if c is cls), None)


def detect_kind(config: Mapping) -> str | None:
    """The kind whose config `config` is: a run.json's `config`, or a checkpoint's saved config
    (bare, or wrapped under the kind's name with other entries beside it); None when it matches
    no kind, or two equally well."""
    if not isinstance(config, Mapping):
        return None
    for name in _WRAPPED_KINDS:
        if name in _KINDS and isinstance(config.get(name), Mapping):
            return name
    keys = set(config)
    if not keys:
        return None
    fits = sorted(
        (len(names), name)
        for name, cls in _KINDS.items()
        if keys <= (names := {f.name for f in dataclasses.fields(cls)})
    )
    if not fits or len(fits) > 1 and fits[0][0] == fits[1][0]:
        return None
    return fits[0][1]


def article(word: str) -> str:
    return "an" if word[:1].lower() in "aeiou" else "a"


# the Flax modules' compute dtype; params, optimizer state and codebooks stay float32
COMPUTE_DTYPES = ("float32", "bfloat16")
# model fields that say how a model computes, not what it is: a resume, a fine-tune or a
# tokenizer's identity (its hash) does not depend on them
COMPUTE_FIELDS = ("compute_dtype",)


def checked_compute_dtype(name: str) -> str:
    """`name` if it is one of COMPUTE_DTYPES, else a ConfigError naming model.compute_dtype."""
    if name not in COMPUTE_DTYPES:
        raise ConfigError(
            f"model.compute_dtype must be one of {', '.join(map(repr, COMPUTE_DTYPES))}, "
            f"got {name!r}"
        )
    return name


def identity_fields(model: Mapping) -> dict:
    """A model section without its COMPUTE_FIELDS."""
    return {k: v for k, v in model.items() if k not in COMPUTE_FIELDS}


def check_same_model(
    saved: Mapping, config, where: str, sections: Sequence[str] = ("model",)
) -> None:
    """Raise if the config sections that define a model differ between a saved run and `config`
    (or the saved run is of another kind: an evaluator's, say, where a tokenizer's is asked).
    COMPUTE_FIELDS may differ (a float32 run resumes in bfloat16)."""
    saved_kind, kind = detect_kind(saved), kind_of_config(config)
    if saved_kind is not None and kind is not None and saved_kind != kind:
        raise ConfigError(
            f"{where}: this is {article(saved_kind)} {saved_kind} run, not {article(kind)} {kind} "
            "run; choose another --workdir"
        )
    now = to_dict(config)
    problems = [
        d
        for s in sections
        for d in diff({s: identity_fields(saved.get(s, {}))}, {s: identity_fields(now[s])})
    ]
    if problems:
        raise ConfigError(
            f"{where}: the saved model config differs from the requested one: "
            + "; ".join(problems)
        )


def load_python_file(path: str | Path, what: str, required: Sequence[str] = ()):
    """The module a .py file (a config or experiment file) defines, with the names it must
    define checked; a ConfigError names the file and what is missing."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{what} file {path} is a directory, expected a .py file")
    if not path.is_file():
        raise ConfigError(f"{what} file {path} not found")
    spec = importlib.util.spec_from_file_location(f"bmocap_{what}_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    missing = [name for name in required if not hasattr(module, name)]
    if missing:
        raise ConfigError(f"{path}: a {what} file defines {', '.join(required)}; missing "
                          f"{', '.join(missing)}")
    return module


def load_config(name_or_path: str, presets: Mapping[str, Any]):
    """A preset by name, or `get_config()` of a Python file (an experiment), its values
    checked (`validate`)."""
    if name_or_path in presets:
        return validate(presets[name_or_path], f"config {name_or_path}")
    path = Path(name_or_path)
    if path.suffix == ".py":
        config = load_python_file(path, "config", ["get_config"]).get_config()
        expected = {type(p) for p in presets.values()}
        if expected and type(config) not in expected:
            names = ", ".join(sorted(c.__name__ for c in expected))
            raise ConfigError(
                f"{path}: get_config() returned a {type(config).__name__}, expected a {names}"
            )
        return validate(config, str(path))
    raise ConfigError(
        f"unknown config {name_or_path!r}: use one of {', '.join(presets)} or a .py file"
    )
