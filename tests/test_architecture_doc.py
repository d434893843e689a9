"""docs/architecture.md's layout tables match the tree: every module or kernel file a table lists
exists, and every Python module under prcl/ and cli/ is listed (a new or moved module must be
added to the page, a removed one taken out)."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "architecture.md"
ROW = re.compile(r"^\| `([^`]+)` \|", re.M)


def listed() -> list:
    return ROW.findall(PAGE.read_text())


def test_every_listed_file_exists():
    rows = listed()
    assert len(rows) > 60 and len(rows) == len(set(rows)), "a row twice"
    missing = [r for r in rows if not (ROOT / r).is_file()]
    assert missing == []


def test_every_module_is_listed():
    rows = set(listed())
    modules = sorted(str(p.relative_to(ROOT)) for folder in ("prcl", "cli")
                     for p in (ROOT / folder).rglob("*.py"))
    assert "prcl/icm/candidates/stepper.py" in modules
    assert [m for m in modules if m not in rows] == []


def test_the_row_pattern_reads_a_table_row():
    assert ROW.findall("| `a/b.py` | its job |\n| module | its one job |\n") == ["a/b.py"]
