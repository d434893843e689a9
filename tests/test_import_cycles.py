"""No import cycle among prcl's modules (prcl/ and cli/, installed as prcl.cli), counting every
import the source holds: module level, inside functions, and under ``if TYPE_CHECKING:`` (a
type-only import is still an edge a reader follows). Parsed with ast, never imported."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: source folder -> the package it installs as
TREES = {"prcl": "prcl", "cli": "prcl.cli", "kernels": "prcl.kernels"}


def module_files() -> dict:
    """{dotted module name: path} of every .py file under the installed trees."""
    out = {}
    for folder, package in TREES.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([package] + parts)] = path
    return out


def imports(name: str, path: Path, modules: dict) -> set:
    """The prcl modules that the file of module `name` imports (a ``from m import x`` names
    m.x where that is a module, else m)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[:len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base
                       for alias in node.names]
        else:
            continue
        for t in targets:
            while t and t not in modules:          # `import prcl.a.b` where prcl.a.b is a name
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def graph() -> dict:
    modules = module_files()
    return {name: imports(name, path, modules) for name, path in modules.items()}


def cycles(edges: dict) -> list:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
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
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_has_no_cycle():
    edges = graph()
    assert len(edges) > 50 and "prcl.icm.candidates.api" in edges and "prcl.cli.options" in edges
    assert cycles(edges) == []


def test_type_checking_and_relative_imports_are_edges():
    edges = graph()
    assert "prcl.icm.factors" in edges["prcl.icm.lowrank"]        # under `if TYPE_CHECKING:`
    assert "prcl.icm.candidates.stepper" in edges["prcl.icm.candidates.api"]
    assert "prcl.icm.candidates" in edges["prcl.icm.indexed"]      # `from .candidates import`


@pytest.mark.parametrize("edges,want", [
    ({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}, [["a", "b", "c"]]),
    ({"a": {"b"}, "b": set(), "c": {"b"}}, []),
    ({"a": {"b"}, "b": {"a"}, "c": {"d"}, "d": {"c"}}, [["a", "b"], ["c", "d"]]),
])
def test_cycles_finds_every_circle(edges, want):
    assert sorted(cycles(edges)) == want
