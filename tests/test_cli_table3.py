"""prcl compare's SPEC 10 columns: able (diagonal kept as an alias), opr, vpr, mcn.

Each column's numbers are the library's on the same data; vpr and mcn need descriptors and
are skipped with a note without them; 'all' lists the new methods (and not the alias).
"""
import json
import re

import numpy as np
import pytest

from prcl import baselines
from prcl.cli.compare import ALIASES, METHODS
from prcl.eval import metrics

from conftest import descriptor_route, run_cli


def route(M, N, seed):
    """conftest's route with what these files hold: S, GThard and the descriptors."""
    d = descriptor_route(M, N, seed)
    return {k: d[k] for k in ("S", "GThard", "D_db", "D_q")}


@pytest.fixture
def files(tmp_path):
    d = route(26, 31, 4)
    full, bare = tmp_path / "full.npz", tmp_path / "bare.npz"
    np.savez(full, **d)
    np.savez(bare, S=d["S"], GThard=d["GThard"])
    return full, bare, d


def ap(A, d):
    return metrics.average_precision(A, d["GThard"])


def test_columns_are_the_library_numbers(cl_handle, files):
    full, _, d = files
    r = run_cli("compare", full, "--methods", "able,diagonal,opr,vpr,mcn", "--json")
    out = json.loads(r.stdout)
    assert out["methods"] == ["able", "diagonal", "opr", "vpr", "mcn"]
    res = out["datasets"][0]["results"]
    want = {"able": ap(baselines.able(d["S"]), d), "opr": ap(baselines.opr(d["S"]), d),
            "vpr": ap(baselines.vpr(d["S"], d["D_db"], d["D_q"]), d),
            "mcn": ap(baselines.mcn(d["D_db"], d["D_q"], seed=0), d)}
    want["diagonal"] = want["able"]
    for m, v in want.items():
        assert res[m]["AP"] == pytest.approx(v, abs=1e-9), m
    assert res["mcn"]["seed"] == 0
    assert not out["notes"]


def test_descriptor_methods_skip_without_descriptors(cl_handle, files):
    _, bare, d = files
    r = run_cli("compare", bare, "--methods", "opr,vpr,mcn", "--json")
    out = json.loads(r.stdout)
    assert list(out["datasets"][0]["results"]) == ["opr"]
    notes = " | ".join(out["notes"])
    assert "vpr skipped on bare: needs descriptors D_db and D_q" in notes
    assert "mcn skipped on bare: needs descriptors D_db and D_q" in notes
    r = run_cli("compare", bare, "--methods", "raw,opr,vpr")
    assert "note: vpr skipped on bare: needs descriptors D_db and D_q" in r.stdout
    assert re.search(r"^AP\s+raw\s+opr\s+vpr", r.stdout, re.M)


def test_all_and_help_list_the_new_methods(cl_handle, files):
    for m in ("able", "opr", "vpr", "mcn"):
        assert m in METHODS
    assert ALIASES == {"diagonal": "able"} and "diagonal" not in METHODS
    text = re.sub(r"-\n\s+", "-", run_cli("compare", "--help").stdout)
    for m in ("able (diagonal)", "opr", "vpr", "mcn"):
        assert m in text
    r = run_cli("compare", files[0], "--methods", "bogus", ok=False)
    assert r.exit_code == 2 and "able, opr, vpr, mcn" in r.output
