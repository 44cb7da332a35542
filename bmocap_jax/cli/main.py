"""Entry point of the `bmocap` command.

Every module of `bmocap_jax.cli` that defines `register(subparsers)` adds its commands; each
command sets `func` to a function taking the parsed arguments and returning an exit status.
User errors (`BmocapError`) and the errors of the files a command reads and writes (OSError,
damaged JSON or text) print one line, `bmocap CMD: error: ...`, and exit with status 2;
`bmocap --debug CMD ...` (or BMOCAP_DEBUG=1) prints the traceback as well.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pkgutil
import sys
import traceback

from bmocap_jax.errors import BmocapError

DEBUG_ENV = "BMOCAP_DEBUG"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bmocap",
        description="Synthetic human motion and motion tokenizers (Beyond MoCap) in JAX.",
    )
    parser.add_argument(
        "--debug",
        action="store_true",
        help=f"on an error, print the traceback too (or set {DEBUG_ENV}=1)",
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


def error_message(exc: BaseException) -> str | None:
    """The one-line message for a user's error (a BmocapError, or an OS or file-format error the
    command met reading or writing a file); None for anything else (a bug: its traceback
    shows)."""
    if isinstance(exc, BmocapError):
        return str(exc)
    if isinstance(exc, OSError):
        from bmocap_jax.fileio import os_error_reason

        names = [os.fsdecode(n) for n in (exc.filename, exc.filename2) if n is not None]
        return f"{' -> '.join(names) or 'a file'}: {os_error_reason(exc)}"
    if isinstance(exc, json.JSONDecodeError):
        return (f"a JSON file is damaged ({exc.msg}: line {exc.lineno} column {exc.colno}); "
                "run with --debug to see which")
    if isinstance(exc, UnicodeDecodeError):
        return (f"a file read as text is not UTF-8 ({exc.reason} at byte {exc.start}); "
                "run with --debug to see which")
    return None


def _debug(args: argparse.Namespace) -> bool:
    return bool(getattr(args, "debug", False)) or os.environ.get(DEBUG_ENV, "") not in ("", "0")


def _quiet_progress_off_terminal() -> None:
    """Progress bars redraw in place on a terminal; into a log file or CI every redraw is a new
    line, so there they redraw at most once a minute (TQDM_MININTERVAL; set it to override)."""
    if not sys.stderr.isatty():
        os.environ.setdefault("TQDM_MININTERVAL", "60")


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    _quiet_progress_off_terminal()
    _enable_compilation_cache()
    parser = build_parser()
    args = parser.parse_args(argv)
    action = getattr(args, f"{args.command}_command", None)  # e.g. 'eval' of 'tokenizer eval'
    command = f"{args.command} {action}" if isinstance(action, str) else args.command
    try:
        status = args.func(args)
    except KeyboardInterrupt:
        print(f"bmocap {command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - user errors become one line; others re-raise
        message = error_message(exc)
        if message is None:
            raise
        if _debug(args):
            traceback.print_exc()
        print(f"bmocap {command}: error: {message}", file=sys.stderr)
        return 2
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
