"""Issue 27: `prcl selftest` (cli/selftest.py, prcl.selftest). Every path passes on both PoCL
builds (the whole selftest per device); the table and the JSON carry one row per path and the
device's limits; a broken kernel (injected: wrong numbers, or one that does not build) is a
readable FAIL row and exit status 1, the other paths still run. (Rusticl and Oclgrind:
tests/test_conformance.py.)"""
import json

import pytest

import prcl
from prcl import device, selftest
from prcl.selftest.cases import CASES

from conftest import run_cli

SEQ_LINE = "out[(size_t)i * N + j] = prcl_seq_value(P, M, N, i, j);"


def pocl_devices():
    try:
        devs = prcl.devices()
    except prcl.DeviceError:
        return ["0:0"]        # cl_handle then fails (CI) or skips
    return [d.id for d in devs if "Portable Computing Language" in d.platform] or ["0:0"]


@pytest.mark.parametrize("dev", pocl_devices())
def test_every_path_passes_on_each_pocl(cl_handle, dev):
    rows = []
    report = selftest.run(dev, progress=rows.append)
    assert [r.path for r in report.rows] == list(CASES) + ["build.every-kernel-file"] and rows == report.rows
    assert report.size == (41, 33) and report.limits["wg"] >= 1
    assert report.ok, [r for r in report.rows if not r.ok]
    assert all(0 <= r.max_error < 2e-4 and r.ms >= 0 for r in report.rows[:-1])
    assert report.rows[-1].max_error is None and "-  pass" in report.table().splitlines()[-3]


def test_table_and_json(cl_handle):
    out = run_cli("selftest", "--path", "dense.mul.opencl", "--path", "seqconv", "--size", "tiny").stdout
    lines = out.splitlines()
    assert lines[0].startswith("device: ") and lines[1].startswith("limits: wg ")
    assert "problem: 17 x 13" in out
    rows = [ln.split() for ln in lines if ln.startswith(("dense.", "seqconv"))]
    assert [r[0] for r in rows] == ["dense.mul.opencl", "seqconv"]
    assert all(r[2] == "pass" and float(r[1]) < 2e-4 for r in rows)
    assert "2 of 2 passed" in out
    data = json.loads(run_cli("selftest", "--json", "--path", "delta", "--size", "tiny").stdout)
    assert data["ok"] is True and [r["path"] for r in data["rows"]] == ["delta"]
    assert set(data["limits"]) >= {"wg", "local", "alloc", "global", "unified"}


@pytest.fixture
def fresh_programs(cl_handle, monkeypatch):
    """A new handle (its own program cache) for this test only: a broken kernel built here is
    not seen by later tests."""
    monkeypatch.setattr(device, "_handles", {})


def _break(monkeypatch, new):
    src = device.kernel_source

    def broken(name, _seen=None):
        text = src(name, _seen)
        if name == "seqconv.cl":
            assert SEQ_LINE in text
            text = text.replace(SEQ_LINE, new)
        return text
    monkeypatch.setattr(device, "kernel_source", broken)


def test_a_wrong_kernel_is_a_readable_fail_row(fresh_programs, monkeypatch):
    _break(monkeypatch, SEQ_LINE.replace("= prcl", "= 0.5f * prcl"))
    r = run_cli("selftest", "--path", "seqconv", "--path", "delta", "--size", "tiny", ok=False)
    assert r.exit_code == 1
    row = next(ln for ln in r.output.splitlines() if ln.startswith("seqconv "))
    assert "FAIL" in row and "beyond the tolerance 2e-05 (close)" in row
    assert float(row.split()[1]) > 0.01
    assert next(ln for ln in r.output.splitlines() if ln.startswith("delta ")).split()[2] == "pass"
    assert r.output.rstrip().endswith("1 path(s) failed on " + device.get_handle(None).description)
    assert "Traceback" not in r.output


def test_a_kernel_that_does_not_build_is_a_fail_row(fresh_programs, monkeypatch):
    _break(monkeypatch, SEQ_LINE + " this is not C;")
    r = run_cli("selftest", "--json", "--path", "seqconv", "--size", "tiny", ok=False)
    assert r.exit_code == 1 and r.stderr.startswith("Error: 1 path(s) failed")
    data = json.loads(r.stdout)
    row, = data["rows"]
    assert not data["ok"] and row["max_error"] is None
    assert row["note"].startswith("BuildError: building seqconv.cl for ")


def test_unknown_path_is_one_line(cl_handle):
    r = run_cli("selftest", "--path", "no.such.path", ok=False)
    assert r.exit_code == 1 and "unknown selftest path(s) no.such.path" in r.output
    assert len(r.output.strip().splitlines()) == 1
