"""Issue 17: the package's layers. Every prcl module's imports are read from its source (ast):
the import graph has no cycle, nothing imports from a layer above its own, every import of a
prcl module is at the top of its file, and function-local imports are only the optional heavy
dependencies (pyopencl behind prcl.device's clear error, matplotlib, scipy, h5py, faiss,
threadpoolctl)."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: Lowest first. A module may import its own layer and the layers below it.
LAYERS = [
    ("base", ["prcl.errors", "prcl.params", "prcl.validate", "prcl.seqlines", "prcl.drivers",
              "prcl.limits", "prcl.device",
              "prcl.memory", "prcl.io", "prcl.hdf5", "prcl.pairs", "prcl.ann", "prcl.ivf", "prcl.calibrate",
              "prcl.persist", "prcl.interrupt"]),
    ("eval", ["prcl.eval"]),
    ("reference", ["prcl.reference"]),
    ("baselines", ["prcl.baselines"]),
    ("defaults", ["prcl.auto"]),
    ("icm", ["prcl.icm"]),
    ("online", ["prcl.online"]),
    ("api", ["prcl"]),
    ("cli", ["prcl.cli"]),
]
#: What a function may import for itself (optional or heavy, imported on first use).
LOCAL_OK = ("pyopencl", "matplotlib", "scipy", "h5py", "faiss", "threadpoolctl")


def modules():
    """{module name: path} of prcl/ and cli/ (installed as prcl.cli)."""
    out = {}
    for base, pkg in ((ROOT / "prcl", "prcl"), (ROOT / "cli", "prcl.cli")):
        for p in sorted(base.rglob("*.py")):
            rel = p.relative_to(base).with_suffix("").parts
            if rel[-1] == "__init__":
                rel = rel[:-1]
            out[".".join((pkg,) + rel)] = p
    return out


MODULES = modules()


def layer(mod: str) -> int:
    best, rank = -1, None
    for k, (_, prefixes) in enumerate(LAYERS):
        for pre in prefixes:
            if (mod == pre or mod.startswith(pre + ".")) and len(pre) > best:
                best, rank = len(pre), k
    return rank


def _resolve(mod, node):
    """The absolute prcl module names an import node brings in."""
    pkg = mod if MODULES[mod].name == "__init__.py" else mod.rsplit(".", 1)[0]
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if node.level:
        parts = pkg.split(".")
        base = ".".join(parts[:len(parts) - node.level + 1])
        target = base + ("." + node.module if node.module else "")
    else:
        target = node.module or ""
    # "from . import x" imports the module x (its package runs first, as for any import);
    # "from . import name" of a name that is no module depends on the package's __init__
    subs = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in MODULES]
    return subs if len(subs) == len(node.names) else subs + [target]


def imports(mod):
    """(top-level prcl imports, function-local imports as (name, line))."""
    tree = ast.parse(MODULES[mod].read_text())
    top, local = set(), []

    def visit(node, in_func, type_only):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                visit(child, in_func, True)
                continue
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                for name in _resolve(mod, child):
                    if in_func:
                        local.append((name, child.lineno))
                    elif not type_only and (name == "prcl" or name.startswith("prcl.")):
                        top.add(name)
            visit(child, in_func or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)),
                  type_only)
    visit(tree, False, False)
    return {m for m in top if m in MODULES}, local


GRAPH = {m: imports(m) for m in MODULES}


def test_every_module_has_a_layer():
    assert [m for m in MODULES if layer(m) is None] == []


@pytest.mark.parametrize("mod", sorted(MODULES))
def test_no_import_from_a_layer_above(mod):
    up = [dep for dep in GRAPH[mod][0] if layer(dep) > layer(mod)]
    assert up == [], f"{mod} ({LAYERS[layer(mod)][0]}) imports from above: {up}"


@pytest.mark.parametrize("mod", sorted(MODULES))
def test_imports_are_at_the_top(mod):
    bad = [f"{name} (line {line})" for name, line in GRAPH[mod][1]
           if not name.split(".")[0] in LOCAL_OK]
    assert bad == [], f"{mod} imports inside a function: {bad}"


def test_the_import_graph_has_no_cycle():
    state, stack = {}, []

    def walk(m):
        state[m] = 1
        stack.append(m)
        for dep in sorted(GRAPH[m][0]):
            if dep == m:
                continue
            if state.get(dep) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(dep):] + [dep]))
            if dep not in state:
                walk(dep)
        stack.pop()
        state[m] = 2
    for m in sorted(MODULES):
        if m not in state:
            walk(m)


def test_the_checks_can_fail():
    """The walker sees a function-local import and resolves relative imports."""
    tree = ast.parse("def f():\n    from .errors import InputError\n")
    node = tree.body[0].body[0]
    assert _resolve("prcl.validate", node) == ["prcl.errors"]
    assert _resolve("prcl.baselines.delta", ast.parse("from . import contrast").body[0]) == [
        "prcl.baselines.contrast"]
    assert _resolve("prcl.pairs", ast.parse("from . import Params").body[0]) == ["prcl"]
    assert layer("prcl.icm.dense") > layer("prcl.baselines.contrast") > layer("prcl.params")
