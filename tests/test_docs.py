"""Docs that cannot rot: README.md and every page of docs/ are checked against the code.

- Every shell block (a fence marked ``sh``, ``console`` or unmarked) runs, in order, one
  folder per page (a page is one session: a block may use the files an earlier block wrote),
  with this interpreter's ``prcl`` and ``python`` first on PATH, and its printed output is the
  page's: an ``sh`` block's stdout is the ``text`` block right after it; a ``console`` block's
  ``$ command`` lines are each followed by what the command prints (stdout, or stderr where it
  fails: then its ``Error:`` line). ``...`` in the page's output stands for any characters (timings,
  the device's name). A block that is not meant to run (the install, long benchmarks,
  placeholder file names) says why in ``<!-- not run: reason -->`` on the line before it.
- Every ``prcl.*`` dotted name on a page exists, and every module on its path imports as
  written (``import prcl.metrics``, not only ``prcl.metrics`` as an attribute).
"""
from __future__ import annotations

import importlib
import os
import re
import shutil
import subprocess
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path

import pytest

import prcl

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md")]) \
    if (ROOT / "README.md").is_file() else []
pytestmark = pytest.mark.skipif(not PAGES, reason="not a source checkout")

SHELL = {"", "sh", "bash", "console"}
NOT_RUN = re.compile(r"^<!--\s*not run:\s*\S.*-->$")
#: prcl's dotted names: prcl.optimize, prcl.io.packaged_path, prcl.Params.replace ...
NAME = re.compile(r"(?<![\w/.])prcl(?:\.[A-Za-z_]\w*)+")


@dataclass
class Block:
    page: Path
    line: int                   # 1-based line of the opening fence
    lang: str
    lines: list
    marker: str | None          # the not-run marker's line, if any
    output: list | None = field(default=None)   # the text block that follows an sh block
    end: int = 0                # 0-based line of the closing fence


def blocks(page: Path) -> list:
    """The fenced blocks of a page, with their not-run markers and sh blocks' output blocks."""
    text = page.read_text().splitlines()
    found, i = [], 0
    while i < len(text):
        if not text[i].startswith("```"):
            i += 1
            continue
        lang = text[i][3:].strip()
        j = i + 1
        while j < len(text) and not text[j].startswith("```"):
            j += 1
        assert j < len(text), f"{page.name}:{i + 1}: unclosed fence"
        prev = next((text[k].strip() for k in range(i - 1, -1, -1) if text[k].strip()), "")
        marker = prev if prev.startswith("<!--") else None
        block = Block(page, i + 1, lang, text[i + 1:j], marker, end=j)
        if lang == "text" and found and found[-1].lang in SHELL and found[-1].output is None \
                and not any(l.strip() for l in text[found[-1].end + 1:i]):
            found[-1].output = block.lines
        found.append(block)
        i = j + 1
    return found


def shell_blocks(page):
    return [b for b in blocks(page) if b.lang in SHELL]


def to_run(page):
    return [b for b in shell_blocks(page) if b.marker is None]


def matches(expected: list, actual: list) -> bool:
    strip = lambda ls: [l.rstrip() for l in "\n".join(ls).strip("\n").splitlines()]
    expected, actual = strip(expected), strip(actual)
    if len(expected) != len(actual):
        return False
    for e, a in zip(expected, actual):
        pattern = ".*".join(re.escape(part) for part in e.split("..."))
        if not re.fullmatch(pattern, a):
            return False
    return True


def shell(script: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
               COLUMNS="200")
    return subprocess.run(["bash", "-e", "-o", "pipefail", "-c", script], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def console_commands(block: Block):
    """[(command, expected output lines)] of a console block."""
    runs = []
    for line in block.lines:
        if line.startswith("$ "):
            runs.append((line[2:], []))
        else:
            assert runs, f"{block.page.name}:{block.line}: a console block starts with '$ '"
            runs[-1][1].append(line)
    return runs


def where(block):
    page = block.page.relative_to(ROOT) if block.page.is_relative_to(ROOT) else block.page.name
    return f"{page}:{block.line}"


# ------------------------------------------------------------------------------- the markers


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_shell_block_runs_or_says_why_not(page):
    for b in shell_blocks(page):
        if b.marker is not None:
            assert NOT_RUN.match(b.marker), \
                f"{where(b)}: the comment before a shell block must be '<!-- not run: reason -->'"
        else:
            assert b.lang in {"sh", "bash", "console"}, \
                f"{where(b)}: a block that runs is marked sh or console (got {b.lang or 'none'})"
            if b.lang in ("sh", "bash"):
                assert b.output is not None or not any("prcl eval" in l or "prcl compare" in l
                                                       for l in b.lines), \
                    f"{where(b)}: a block that prints a table is followed by a text block with it"


def test_the_parser_sees_markers_outputs_and_names(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("x\n<!-- not run: long -->\n```\nprcl compare --packaged\n```\n\n"
                    "```sh\necho hi\n```\n```text\nhi\n```\n```python\nprcl.optimize\n```\n")
    b = blocks(page)
    assert [x.lang for x in b] == ["", "sh", "text", "python"]
    assert b[0].marker == "<!-- not run: long -->" and b[1].marker is None
    assert b[1].output == ["hi"] and b[0].output is None
    assert matches(["a ... c"], ["a bbb c"]) and not matches(["a ... c"], ["a bbb d"])
    assert not matches(["x"], ["x", "y"])
    assert NAME.findall("`prcl.metrics.average_precision(S)`, prcl/icm/x.py, `prcl.Online`.") \
        == ["prcl.metrics.average_precision", "prcl.Online"]


# ------------------------------------------------------------------------------- the runs


def run_page(page: Path, folder: Path) -> list:
    """Run a page's blocks in order in folder; the differences from the page, one message each."""
    problems = []
    for b in to_run(page):
        if b.lang in ("sh", "bash"):
            r = shell("\n".join(b.lines), folder)
            if r.returncode != 0:
                problems.append(f"{where(b)}: exit {r.returncode}\n{r.stderr[-3000:]}")
            elif b.output is not None and not matches(b.output, r.stdout.splitlines()):
                problems.append(f"{where(b)}: the page shows\n" + "\n".join(b.output) +
                                f"\nthe commands print\n{r.stdout}")
            continue
        for command, expected in console_commands(b):
            r = shell(command, folder)
            fails = bool(expected) and expected[0].startswith("Error:")
            out = r.stdout if r.stdout.strip() else r.stderr
            if fails:       # a usage error's "Usage: ..." lines aside: the one line it says
                out = "\n".join(l for l in r.stderr.splitlines() if l.startswith("Error:"))
            if (r.returncode != 0) != fails:
                problems.append(f"{where(b)}: {command}: exit {r.returncode}\n{r.stderr[-3000:]}")
            elif expected and not matches(expected, out.splitlines()):
                problems.append(f"{where(b)}: {command}: the page shows\n" + "\n".join(expected)
                                + f"\nthe command prints\n{out}")
    return problems


@pytest.fixture(scope="module")
def readme_run(tmp_path_factory):
    """README.md's blocks, run once: the other pages start in a copy of its folder (they use
    its gp.npz, DB.csv, S_opt.npz ...), as a reader who followed the README would."""
    folder = tmp_path_factory.mktemp("readme")
    return folder, run_page(ROOT / "README.md", folder)


def test_readme_blocks_print_what_the_page_shows(readme_run):
    assert to_run(ROOT / "README.md"), "the README runs its examples"
    problems = readme_run[1]
    assert not problems, "\n\n".join(problems)


@pytest.mark.parametrize("page", [p for p in PAGES if p.name != "README.md" and to_run(p)],
                         ids=lambda p: p.name)
def test_page_blocks_print_what_the_page_shows(page, readme_run, tmp_path):
    folder = tmp_path / "session"
    shutil.copytree(readme_run[0], folder)
    problems = run_page(page, folder)
    assert not problems, "\n\n".join(problems)


def test_a_wrong_table_on_a_page_is_found(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("```sh\necho 'a  0.450'\n```\n```text\na  0.451\n```\n"
                    "```console\n$ echo b\nb\n$ ls no-such-file\nError: x\n```\n")
    problems = run_page(page, tmp_path)
    assert len(problems) == 2 and "0.451" in problems[0] and "ls no-such-file" in problems[1]


# ------------------------------------------------------------------------------- the names


def documented_names():
    return sorted({n for p in PAGES for n in NAME.findall(p.read_text())})


def resolve(name: str):
    """The object a dotted name stands for; every module on the way imports as written."""
    parts = name.split(".")
    obj = importlib.import_module(parts[0])
    for k in range(1, len(parts)):
        path = ".".join(parts[:k + 1])
        if isinstance(obj, types.ModuleType):
            try:
                obj = importlib.import_module(path)
                continue
            except ModuleNotFoundError as e:
                if e.name != path:
                    raise
        assert hasattr(obj, parts[k]), f"{name}: {'.'.join(parts[:k])} has no {parts[k]!r}"
        obj = getattr(obj, parts[k])
        if isinstance(obj, types.ModuleType):
            importlib.import_module(path)      # prcl.metrics: the attribute and the import path
    return obj


def test_the_docs_name_prcl_things():
    names = documented_names()
    assert "prcl.optimize" in names and "prcl.metrics.average_precision" in names


@pytest.mark.parametrize("name", documented_names())
def test_every_documented_name_exists_and_imports(name):
    resolve(name)


def test_resolve_finds_a_missing_name_and_a_module_that_does_not_import():
    with pytest.raises(AssertionError):
        resolve("prcl.no_such_thing")
    with pytest.raises(AssertionError):
        resolve("prcl.Params.no_such_field")
    assert resolve("prcl.metrics.average_precision") is prcl.eval.metrics.average_precision
