"""The README's Quick start is what CI runs: two commands, the second verbatim in .ci/run."""
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not (ROOT / "README.md").is_file(), reason="not a source checkout")


def quick_start():
    lines = (ROOT / "README.md").read_text().splitlines()
    start = lines.index("## Quick start")
    fences = [i for i in range(start, len(lines)) if lines[i].startswith("```")][:2]
    return [l for l in lines[fences[0] + 1:fences[1]] if l.strip()]


def test_quick_start_has_exactly_two_commands():
    cmds = quick_start()
    assert len(cmds) == 2
    assert "prcl demo" in cmds[0] and "pytest" in cmds[1]


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert quick_start()[1] in ci
