"""Export a tokenizer (and generator) to T2M-GPT's own torch layout (`bmocap export-t2mgpt`).

A model is given as a training workdir, a folder converted by `bmocap import-t2mgpt`, a folder
written by this export, or a T2M-GPT .pth; the writing is `interop.t2mgpt.export`.
"""

from __future__ import annotations

from pathlib import Path

from bmocap_jax.errors import DataError
from bmocap_jax.generator.inference import Generator
from bmocap_jax.interop import t2mgpt
from bmocap_jax.stages import generator as generator_stage
from bmocap_jax.stages import tokenizer as tokenizer_stage
from bmocap_jax.tokenizer.inference import Tokenizer


def _exists(path: Path, flag: str) -> Path:
    if not path.exists():
        raise DataError(f"{flag} {path}: not found (a training workdir, a converted T2M-GPT "
                        "folder, an exported folder or a .pth file)")
    return path


def load_tokenizer_from(path: str | Path) -> tuple[Tokenizer, str]:
    """(tokenizer, how it was found: 'workdir', 'converted', 'export' or 'pth')."""
    path = _exists(Path(path), "--tokenizer")
    if path.is_file():
        return t2mgpt.load_vqvae(path), "pth"
    if t2mgpt.is_converted_folder(path):
        return t2mgpt.load_vqvae(path), "converted"
    if t2mgpt.is_export_folder(path):
        return t2mgpt.load_export(path)[0], "export"
    return tokenizer_stage.load_tokenizer(path), "workdir"


def load_generator_from(path: str | Path, n_head: int | None = None) -> tuple[Generator, str]:
    """(generator, how it was found); `n_head` is needed only for a .pth whose E // 64 is not
    its head count."""
    path = _exists(Path(path), "--generator")
    if path.is_file():
        return t2mgpt.load_transformer(path, n_head=n_head), "pth"
    if t2mgpt.is_converted_folder(path):
        return t2mgpt.load_transformer(path), "converted"
    if t2mgpt.is_export_folder(path):
        gen = t2mgpt.load_export(path)[1]
        if gen is None:
            raise DataError(f"--generator {path}: this exported folder holds no transformer")
        return gen, "export"
    return generator_stage.load_generator(path), "workdir"


def export_t2mgpt(
    out: str | Path,
    tokenizer: str | Path,
    generator: str | Path | None = None,
    *,
    n_head: int | None = None,
) -> dict:
    """Load the models at `tokenizer` (and `generator`), then write T2M-GPT's layout into `out`;
    returns config.json's content (with 'sources').

    A generator trained here records the tokenizer it was trained on; when the tokenizer is a
    workdir too, the two must match (DataError otherwise).
    """
    tok, tok_kind = load_tokenizer_from(tokenizer)
    gen, gen_kind = (None, None) if generator is None else load_generator_from(generator, n_head)
    if gen is not None and tok_kind == "workdir" and gen.meta.get("tokenizer_hash"):
        have = tokenizer_stage.tokenizer_hash(tok)
        if gen.meta["tokenizer_hash"] != have:
            raise DataError(
                f"--generator {generator} was trained on tokens of tokenizer "
                f"{str(gen.meta['tokenizer_hash'])[:12]}, not of --tokenizer {tokenizer} "
                f"({have[:12]}): export the tokenizer it was trained with"
            )
    sources = {"tokenizer": {"path": str(tokenizer), "kind": tok_kind}}
    if gen is not None:
        sources["generator"] = {"path": str(generator), "kind": gen_kind}
    return t2mgpt.export(out, tok, gen, sources=sources)
