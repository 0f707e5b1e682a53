"""Data flows one way: a subpackage imports only subpackages of its own floor or below (docs/architecture.md).

Every ``import mdgd_pyg.X`` / ``from mdgd_pyg.X import ...`` is read from the source, including the lazy imports
inside functions, so a late import cannot hide an upward dependency."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "mdgd_pyg"

# Floor of each top-level module or subpackage; "__init__" is the package's own facade.
FLOORS = {
    "errors": 0, "config": 0, "arrays": 0, "preload": 0, "geometry": 0, "synth": 0, "executors": 0,
    "data": 1, "io": 1, "metrics": 1, "datasets": 1, "sim": 1,
    "frontend": 2,
    "graph": 3, "fine": 3,
    "nn": 4,
    "weights": 5,
    "sync": 6,
    "train": 7,
    "pipeline": 8,
    "report": 9, "report_colors": 9, "report_html": 9, "commands": 9, "cli": 9, "__init__": 9,
}  # fmt: skip


def _imports() -> list[tuple[str, str, str]]:
    """``(importing unit, imported unit, file)`` for every import of the package by itself."""
    out = []
    for f in sorted(PACKAGE.rglob("*.py")):
        me = f.relative_to(PACKAGE).parts[0].removesuffix(".py")
        for node in ast.walk(ast.parse(f.read_text())):
            names = [node.module] if isinstance(node, ast.ImportFrom) and node.module else \
                [a.name for a in node.names] if isinstance(node, ast.Import) else []
            for name in names:
                parts = name.split(".")
                if parts[0] == "mdgd_pyg":
                    out.append((me, parts[1] if len(parts) > 1 else "__init__", str(f.relative_to(PACKAGE))))
    return out


def test_every_unit_has_a_floor():
    units = {p.name.removesuffix(".py") for p in PACKAGE.iterdir() if p.suffix == ".py" or (p / "__init__.py").exists()}
    assert units <= set(FLOORS), f"give these a floor in FLOORS: {sorted(units - set(FLOORS))}"


def test_no_module_imports_upward():
    up = [f"{f}: {a} (floor {FLOORS[a]}) imports {b} (floor {FLOORS[b]})" for a, b, f in _imports()
          if FLOORS[b] > FLOORS[a]]
    assert not up, "\n".join(up)


def test_the_rules_the_stages_rely_on():
    pairs = {(a, b) for a, b, _ in _imports()}
    assert ("weights", "train") not in pairs and ("train", "pipeline") not in pairs
    assert ("frontend", "graph") not in pairs and ("frontend", "pipeline") not in pairs
