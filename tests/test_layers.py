"""The package's imports point down the layer order of docs/architecture.md, and form no cycle."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "bmocap_jax"

# layer of each top-level module or subpackage; an import must go to a strictly lower layer
LAYERS = {
    "errors": -1,  # base, below the rest of base: every module may raise its errors
    "rng": 0, "configs": 0, "fileio": 0,
    "skeleton": 1,
    "features": 2,
    "data": 3, "infra": 3,
    "synthesis": 4, "tokenizer": 4, "generator": 4, "evaluation": 4, "viz": 4,
    "interop": 5,
    "stages": 6,
    "cli": 7,
}
CLI_SHARED = "bmocap_jax.cli.arguments"  # the one CLI module other command modules may import


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path) -> set[str]:
    """Every bmocap_jax module `path` imports, at any depth (function-level imports included)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("bmocap_jax"))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.startswith("bmocap_jax"):
                out.add(target)
                out.update(
                    f"{target}.{a.name}" for a in node.names if _is_module(f"{target}.{a.name}")
                )
    return out


def _is_module(name: str) -> bool:
    rel = Path(*name.split(".")[1:])
    return (PACKAGE / rel).with_suffix(".py").is_file() or (PACKAGE / rel / "__init__.py").is_file()


def top(name: str) -> str:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else ""


def import_graph() -> dict[str, set[str]]:
    return {
        module_name(p): {m for m in imported_modules(p) if _is_module(m)}
        for p in PACKAGE.rglob("*.py")
    }


def test_every_package_has_a_layer():
    tops = {top(module_name(p)) for p in PACKAGE.rglob("*.py")} - {""}
    assert tops <= set(LAYERS), (
        f"packages without a layer in docs/architecture.md: {sorted(tops - set(LAYERS))}"
    )


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    wrong = []
    for module, targets in graph.items():
        here = top(module)
        if not here:
            continue
        for target in targets:
            there = top(target)
            if there and there != here and LAYERS[there] >= LAYERS[here]:
                wrong.append(f"{module} -> {target} (layer {LAYERS[here]} -> {LAYERS[there]})")
    return sorted(wrong)


def test_imports_point_down():
    wrong = upward_imports(import_graph())
    assert not wrong, "imports that point up or sideways:\n" + "\n".join(wrong)


def test_cli_commands_do_not_import_each_other():
    wrong = []
    for module, targets in import_graph().items():
        if top(module) != "cli" or module in ("bmocap_jax.cli", "bmocap_jax.cli.main"):
            continue
        wrong += [f"{module} -> {t}" for t in targets
                  if top(t) == "cli" and t not in (CLI_SHARED, "bmocap_jax.cli")]
    assert not wrong, "\n".join(wrong)


def test_no_import_cycle():
    graph = import_graph()
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if nxt == node or nxt.startswith(node + ".") and node in graph and _is_package(node):
                continue  # a package importing its own submodules
            if state.get(nxt) == 1:
                cycle = path[path.index(nxt):] + [nxt] if nxt in path else path + [nxt]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if state.get(nxt) is None:
                visit(nxt, path + [nxt])
        state[node] = 2

    for node in sorted(graph):
        if state.get(node) is None:
            visit(node, [node])


def _is_package(name: str) -> bool:
    return (PACKAGE / Path(*name.split(".")[1:]) / "__init__.py").is_file()


def test_the_checker_sees_bad_imports():
    """Upward and sideways imports are caught; downward ones and the package's own are not."""
    graph = {
        "bmocap_jax.tokenizer.steps": {"bmocap_jax.stages.tokenizer", "bmocap_jax.infra.state",
                                       "bmocap_jax.tokenizer.model"},
        "bmocap_jax.data.toy": {"bmocap_jax.infra.logging", "bmocap_jax.features.humanml3d"},
        "bmocap_jax.synthesis.pipeline": {"bmocap_jax.evaluation.metrics"},
    }
    assert upward_imports(graph) == [
        "bmocap_jax.data.toy -> bmocap_jax.infra.logging (layer 3 -> 3)",
        "bmocap_jax.synthesis.pipeline -> bmocap_jax.evaluation.metrics (layer 4 -> 4)",
        "bmocap_jax.tokenizer.steps -> bmocap_jax.stages.tokenizer (layer 4 -> 6)",
    ]
    found = imported_modules(PACKAGE / "stages" / "tokenizer.py")
    assert "bmocap_jax.tokenizer.inference" in found and "bmocap_jax.infra.checkpointing" in found
