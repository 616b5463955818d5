"""The package's layers (README, Layout): each may import only the layers drawn below it."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "mvd_pipeline"
BASE = {"mvd_pipeline", "errors", "atomic", "locks", "signals", "progress", "image_size", "views"}
LOWER = {
    "envs": BASE,
    "data": BASE,
    "models": BASE,
    "config": BASE | {"models"},
    "runs": BASE | {"config", "data", "envs", "models"},
    "stages": BASE | {"config", "data", "envs", "models", "runs"},
}


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def imports_by_file() -> dict[str, set[str]]:
    found = {}
    for file in PACKAGE.rglob("*.py"):
        names = set()
        for node in ast.walk(ast.parse(file.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module)
            elif isinstance(node, ast.Import):
                names.update(alias.name for alias in node.names)
        found[str(file.relative_to(PACKAGE.parent))] = {n for n in names if n.split(".")[0] == "mvd_pipeline"}
    return found


def test_every_layer_imports_only_the_layers_below_it():
    found = imports_by_file()
    assert "mvd_pipeline/stages/collect.py" in found and "mvd_pipeline/data/cache.py" in found
    wrong = []
    for file, modules in found.items():
        own = _layer(".".join(Path(file).with_suffix("").parts))
        allowed = LOWER.get(own)
        if allowed is None:  # a base module may use other base modules; the CLI may use anything
            allowed = BASE if own in BASE else None
        if allowed is None:
            continue
        wrong += [f"{file} imports {m}" for m in sorted(modules) if _layer(m) not in allowed | {own}]
    assert not wrong, "\n".join(wrong)


def test_no_relative_imports():
    """The layer check reads absolute imports; a relative one would slip past it."""
    relative = [
        str(file)
        for file in PACKAGE.rglob("*.py")
        if any(isinstance(n, ast.ImportFrom) and n.level > 0 for n in ast.walk(ast.parse(file.read_text())))
    ]
    assert not relative
