"""No import cycles between the package's modules, and no long functions in the two compositions
(``fine/joint.py``, ``pipeline/register.py``).

The import graph is read from the source with ``ast``: every ``import mdgd_pyg.X`` / ``from mdgd_pyg.X import y``
anywhere in a module, the lazy ones inside functions included (a late import still closes a cycle, it only moves
the failure to run time). ``from P import y`` counts as an import of the module ``P.y`` where that is a module of the
package, else of ``P``. The parent packages that Python also imports on the way (``mdgd_pyg.frontend`` for
``mdgd_pyg.frontend.stages``) are not edges: they hold no code the child could depend on.

The two cycles this test was written against (``frontend.retrieval`` <-> ``frontend.stages``,
``report`` <-> ``report_html``) were removed by moving what both sides shared one floor down
(``frontend/jobmap.py``, ``report_colors.py``); the package had no other cycle then.
"""

from __future__ import annotations

import ast
from pathlib import Path

import networkx as nx

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "mdgd_pyg"

#: the pairs that once formed cycles: neither may reach the other and back again
FORMER_CYCLES = [("mdgd_pyg.frontend.retrieval", "mdgd_pyg.frontend.stages"),
                 ("mdgd_pyg.report", "mdgd_pyg.report_html")]

#: the longest function (``end_lineno - lineno`` of its ``def``) allowed in the compositions
MAX_FUNCTION_LINES = 100
COMPOSITIONS = ("mdgd_pyg/fine/joint.py", "mdgd_pyg/pipeline/register.py")


def _modules(package: Path) -> dict[str, Path]:
    """Dotted name -> file of every module under ``package`` (a package by its ``__init__.py``)."""
    out = {}
    for f in sorted(package.rglob("*.py")):
        parts = list(f.relative_to(package.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = f
    return out


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The package module that importing ``name`` runs: ``name`` itself, or its nearest enclosing module (an
    attribute imported by a dotted name); ``None`` for anything outside the package."""
    while name not in modules and "." in name:
        name = name.rsplit(".", 1)[0]
    return name if name in modules else None


def import_graph(package: Path) -> nx.DiGraph:
    """Modules of ``package`` and an edge ``a -> b`` for each import of ``b`` anywhere in ``a`` (lazy ones too)."""
    modules = _modules(package)
    g = nx.DiGraph()
    g.add_nodes_from(modules)
    for me, f in modules.items():
        is_pkg = f.name == "__init__.py"
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"), str(f))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the module's package, one level up per extra dot
                    pkg = me.split(".") if is_pkg else me.split(".")[:-1]
                    pkg = pkg[: len(pkg) - (node.level - 1)]
                    base = ".".join(pkg + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            else:
                continue
            for t in targets:
                r = _resolve(t, modules)
                if r is not None and r != me:
                    g.add_edge(me, r)
    return g


def _long_functions(source: str, limit: int) -> list[tuple[str, int]]:
    """``(name, lines)`` of every function (methods and nested ones too) whose ``def`` spans more than ``limit``
    lines after its first (``end_lineno - lineno``)."""
    return [(n.name, n.end_lineno - n.lineno) for n in ast.walk(ast.parse(source))
            if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef) and n.end_lineno - n.lineno > limit]


def test_the_package_has_no_import_cycle():
    cycles = sorted(" -> ".join([*c, c[0]]) for c in nx.simple_cycles(import_graph(PACKAGE)))
    assert not cycles, "import cycles (move what both sides share into a module below them):\n" + "\n".join(cycles)


def test_the_former_cycles_stay_broken():
    g = import_graph(PACKAGE)
    for a, b in FORMER_CYCLES:
        assert a in g and b in g, f"{a} or {b} was renamed: update FORMER_CYCLES"
        assert not (nx.has_path(g, a, b) and nx.has_path(g, b, a)), f"{a} and {b} import each other again"


def test_the_import_graph_sees_lazy_and_relative_imports(tmp_path):
    """The reader finds a cycle closed only by a function-level import, and one through a relative import, so the
    tests above can fail."""
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.sub import b\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from pkg import a\n    return a\n")
    (pkg / "sub" / "c.py").write_text("from . import d\n")
    (pkg / "sub" / "d.py").write_text("import pkg.sub.c\n")
    (pkg / "e.py").write_text("import numpy\nfrom pkg.sub.d import something\n")
    g = import_graph(pkg)
    assert sorted(sorted(c) for c in nx.simple_cycles(g)) == [["pkg.a", "pkg.sub.b"], ["pkg.sub.c", "pkg.sub.d"]]
    assert set(g.successors("pkg.e")) == {"pkg.sub.d"}


def test_no_function_in_the_compositions_is_longer_than_the_limit():
    long = [f"{path}: {name} ({n} lines)" for path in COMPOSITIONS
            for name, n in _long_functions((ROOT / path).read_text(encoding="utf-8"), MAX_FUNCTION_LINES)]
    assert not long, f"split these into named steps of at most {MAX_FUNCTION_LINES} lines:\n" + "\n".join(long)


def test_the_length_check_catches_a_long_function():
    lines = [f"x{k} = {k}" for k in range(MAX_FUNCTION_LINES)]
    at_limit = "def edge():\n" + "".join(f"    {s}\n" for s in lines)  # the def and 100 lines: 100 after it
    over = "class C:\n    def long(self):\n" + "".join(f"        {s}\n" for s in lines) + "        return 0\n"
    assert _long_functions(at_limit, MAX_FUNCTION_LINES) == []
    assert _long_functions(over, MAX_FUNCTION_LINES) == [("long", MAX_FUNCTION_LINES + 1)]  # a method counts too
