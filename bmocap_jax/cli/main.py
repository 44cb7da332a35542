"""Entry point of the `bmocap` command.

Every module of `bmocap_jax.cli` that defines `register(subparsers)` adds its commands; each
command sets `func` to a function taking the parsed arguments and returning an exit status.
User errors (`BmocapError`) print one clear line and exit with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

from bmocap_jax.errors import BmocapError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bmocap",
        description="Synthetic human motion and motion tokenizers (Beyond MoCap) in JAX.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    import bmocap_jax.cli as package

    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        if info.name in ("main",) or info.name.startswith("_"):
            continue
        module = importlib.import_module(f"bmocap_jax.cli.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    return parser


def _enable_compilation_cache() -> None:
    """Reuse compiled XLA programs across runs (~/.cache/bmocap_jax/xla; BMOCAP_NO_COMPILE_CACHE=1
    turns it off, JAX_COMPILATION_CACHE_DIR picks another folder). Programs are keyed by their
    exact computation, so a changed model never loads a stale one."""
    if os.environ.get("BMOCAP_NO_COMPILE_CACHE") or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    import jax

    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    jax.config.update("jax_compilation_cache_dir", os.path.join(base, "bmocap_jax", "xla"))


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    _enable_compilation_cache()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.func(args)
    except BmocapError as exc:
        print(f"bmocap {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bmocap {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
