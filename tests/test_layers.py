"""The layers as STYLE.md draws them, read from the source with ``ast``: ``design``
imports neither ``validation`` nor the shell, ``validation`` does not import the shell,
no two modules import each other through any chain, and nothing imports the folders
by their bare names (they install as ``dualservo.design`` and ``dualservo.validation``,
so an installed dualservo cannot clash with another ``design`` or ``validation``)."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# folder -> the package it installs as (pyproject.toml [tool.setuptools.package-dir])
PACKAGES = {"design": "dualservo.design", "validation": "dualservo.validation", "dualservo": "dualservo"}
SHELL, DESIGN, VALIDATION = "shell", "design", "validation"


def _modules() -> dict[str, Path]:
    out = {}
    for folder, package in PACKAGES.items():
        for f in sorted((ROOT / folder).rglob("*.py")):
            parts = f.relative_to(ROOT / folder).with_suffix("").parts
            name = ".".join((package, *parts))
            out[name.removesuffix(".__init__")] = f
    return out


MODULES = _modules()


def _layer(module: str) -> str:
    if module.startswith("dualservo.design"):
        return DESIGN
    if module.startswith("dualservo.validation"):
        return VALIDATION
    return SHELL


def _imports(path: Path, module: str) -> set[str]:
    """Every module of the project that ``path`` imports, anywhere in the file."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            # the longest project module the name starts with
            parts = name.split(".")
            for k in range(len(parts), 0, -1):
                candidate = ".".join(parts[:k])
                if candidate in MODULES and candidate != module:
                    found.add(candidate)
                    break
    return found


GRAPH = {m: _imports(p, m) for m, p in MODULES.items()}


def test_no_bare_imports_of_the_folders():
    bad = []
    for m, p in MODULES.items():
        for node in ast.walk(ast.parse(p.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module
                     else [])
            bad += [f"{m}: import {n}" for n in names if n.split(".")[0] in ("design", "validation")]
    assert not bad, "import the layers as dualservo.design / dualservo.validation:\n" + "\n".join(bad)


@pytest.mark.parametrize("layer, forbidden", [(DESIGN, {VALIDATION, SHELL}), (VALIDATION, {SHELL})])
def test_imports_go_one_way(layer, forbidden):
    up = sorted(f"{m} -> {t}" for m, ts in GRAPH.items() if _layer(m) == layer and m != "dualservo"
                for t in ts if _layer(t) in forbidden and t != "dualservo")
    assert not up, f"{layer}/ imports from a layer above it:\n" + "\n".join(up)


def test_no_import_cycle():
    # Tarjan's strongly connected components; any with two or more modules is a cycle
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in GRAPH:
        if v not in index:
            visit(v)
    assert not cycles, f"modules importing each other: {cycles}"


def test_the_layers_install_under_dualservo():
    design = importlib.import_module("dualservo.design")
    validation = importlib.import_module("dualservo.validation")
    assert Path(design.__file__).parent == ROOT / "design"
    assert Path(validation.__file__).parent == ROOT / "validation"


def test_the_graph_sees_the_imports():
    # the reading itself: a known edge in each direction that is allowed
    assert "dualservo.design.lti" in GRAPH["dualservo.design.rdob"]
    assert "dualservo.design.passes" in GRAPH["dualservo.validation.judge"]
    assert "dualservo.validation.judge" in GRAPH["dualservo.studies"]
