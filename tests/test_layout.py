"""The shape of the house: small modules, no import circles, dependencies pointing one way.

Every ``import`` and ``from ... import`` of the three packages counts, including the ones inside
functions (a lazy import still ties two modules together). Imports are resolved to the project
module they name (``from .. import catalog`` → ``jumpstart_zoo.catalog``; ``import
jumpstart_zoo as jz`` → the package's ``__init__``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from conftest import ROOT

PACKAGES = ("jumpstart_zoo", "eval_harness", "jumpstart_site")
#: The size a module may reach before it is split along its concepts (the team's rule).
MAX_LINES = 600


def _modules() -> dict[str, tuple[Path, bool]]:
    """``{dotted name: (path, is package __init__)}`` of every module of the three packages."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            out[".".join(parts[:-1] if is_pkg else parts)] = (path, is_pkg)
    return out


def _targets(mods: dict, name: str, is_pkg: bool, node: ast.Import | ast.ImportFrom) -> set[str]:
    """The project modules an import statement of module ``name`` imports."""
    if isinstance(node, ast.Import):
        wanted = [a.name for a in node.names]
    else:
        if node.level:
            base = name.split(".") if is_pkg else name.split(".")[:-1]
            base = base[: len(base) - (node.level - 1)]
            prefix = ".".join(base + ([node.module] if node.module else []))
        else:
            prefix = node.module or ""
        wanted = [f"{prefix}.{a.name}" if f"{prefix}.{a.name}" in mods else prefix for a in node.names]
    found = set()
    for w in wanted:
        while w and w not in mods:
            w = w.rpartition(".")[0]
        if w and w != name:
            found.add(w)
    return found


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    graph: dict[str, set[str]] = {}
    for name, (path, is_pkg) in mods.items():
        edges: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import | ast.ImportFrom) and getattr(node, "module", "") != "__future__":
                edges |= _targets(mods, name, is_pkg, node)
        graph[name] = edges
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    x = stack.pop()
                    on_stack.discard(x)
                    comp.append(x)
                    if x == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_no_import_circles():
    assert _cycles(_graph()) == []


def test_the_circle_finder_finds_a_circle():
    """The check above can fail: a made-up circle of three modules and a self-contained one."""
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert _cycles(graph) == [["a", "b", "c"]]


def test_dependencies_point_one_way():
    """``jumpstart_zoo`` imports neither the harness nor the site; the harness not the site."""
    bad = [(m, t) for m, targets in _graph().items() for t in targets
           if (m.startswith("jumpstart_zoo") and t.split(".")[0] in ("eval_harness", "jumpstart_site"))
           or (m.startswith("eval_harness") and t.startswith("jumpstart_site"))]
    assert bad == []


@pytest.mark.parametrize("package", PACKAGES)
def test_modules_stay_small(package):
    sizes = {str(p.relative_to(ROOT)): len(p.read_text().splitlines())
             for p in (ROOT / package).rglob("*.py")}
    assert {f: n for f, n in sizes.items() if n > MAX_LINES} == {}
