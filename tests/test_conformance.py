"""Issue 27: the device-conformance tier. Every selftest path (prcl.selftest.cases: dense mul /
min on both reduce paths, causal, half, enhance, accelerate, descriptors, candidates, SeqConv,
the baselines, online) runs in its own process on two OpenCL implementations other than PoCL:

- **Oclgrind** (an OpenCL 1.2 simulator, registered by a one-line .icd file in a folder named
  by OCL_ICD_VENDORS) with its memory checks and OCLGRIND_DATA_RACES=1: the path must match the
  float64 reference AND Oclgrind must report nothing on stderr (an invalid access, a read of a
  buffer mapped for writing, a data race between work-items: any report fails the test);
- **Mesa's Rusticl on llvmpipe** (RUSTICL_ENABLE=llvmpipe; another compiler, 32 KiB of local
  memory): the path must match the float64 reference.

Oclgrind runs the "tiny" problem (17 x 13, the selftest's default there), Rusticl the "small"
one (41 x 33). Each check is shown to fail: the map bug of issue 27 restored (the host BLAS's
view of D0 mapped for writing while prcl_reduce reads it) gives Oclgrind reports, a broken
kernel a failed row on Rusticl, a racy one Oclgrind race reports. Under CI=true a missing
driver is a failure (.ci/run installs oclgrind and mesa-opencl-icd), elsewhere a skip.
"""
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from prcl.selftest.cases import CASES

#: Where Debian / Ubuntu's oclgrind package puts its ICD library.
OCLGRIND_LIBS = ("/usr/lib/oclgrind/liboclgrind-rt-icd.so",
                 "/usr/lib/x86_64-linux-gnu/liboclgrind-rt-icd.so",
                 "/usr/lib/aarch64-linux-gnu/liboclgrind-rt-icd.so",
                 "/usr/local/lib/liboclgrind-rt-icd.so")
#: Lines of an Oclgrind report: each diagnostic names the kernel ("\tKernel: name"); the
#: others are its headlines ("Invalid read ...", "Write-write data race ...", "Oclgrind: ...").
REPORT = re.compile(r"^\s*Kernel: |oclgrind|^Invalid |data race|^Uninitiali[sz]ed|"
                    r"^Work-group divergence|^Unaligned", re.I)
_CLEAN = ("PRCL_DEVICE", "PYOPENCL_CTX", "OCL_ICD_FILENAMES", "OCL_ICD_VENDORS", "PRCL_LIMITS",
          "PRCL_REDUCE_PATH", "RUSTICL_ENABLE")

#: Run the CLI's selftest (argv after the code); PATCH (may be empty) runs first.
CHILD = """
import sys
{patch}
from prcl.cli.main import main
main(["selftest", "--json"] + sys.argv[1:])
"""

#: Issue 27's bug, restored: the host BLAS's view of D0 stays mapped for writing.
MAP_BUG = """
import prcl.icm.reduce as r
_init = r._Side.__init__
def _init_with_bug(self, handle, *a, **k):
    _init(self, handle, *a, **k)
    if self.host is not None and self._hostcopy is None:
        cl, n = handle.cl, self.host.shape[0]
        self._map.base.release(handle.queue)
        flat, _ = cl.enqueue_map_buffer(handle.queue, self.buf, cl.map_flags.READ | cl.map_flags.WRITE,
                                        0, (n * n + r.SLACK_FLOATS,), r.np.float32)
        self.host, self._map = flat[:n * n].reshape(n, n), flat
r._Side.__init__ = _init_with_bug
"""


def broken_kernel(old, new, file="seqconv.cl"):
    """PATCH code that builds kernels/``file`` with ``old`` replaced by ``new``."""
    return f"""
import prcl.device as d
_src = d.kernel_source
def _broken(name, _seen=None):
    text = _src(name, _seen)
    if name == {file!r}:
        assert {old!r} in text
        text = text.replace({old!r}, {new!r})
    return text
d.kernel_source = _broken
"""


SEQ_LINE = "out[(size_t)i * N + j] = prcl_seq_value(P, M, N, i, j);"


def _missing(what):
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"CI=true but {what} (.ci/run installs oclgrind and mesa-opencl-icd)")
    pytest.skip(what)


@pytest.fixture(scope="module")
def oclgrind_env(tmp_path_factory):
    lib = next((p for p in OCLGRIND_LIBS if Path(p).is_file()), None)
    if lib is None:
        _missing("Oclgrind's liboclgrind-rt-icd.so is not installed")
    vendors = tmp_path_factory.mktemp("icd")
    (vendors / "oclgrind.icd").write_text(lib + "\n")
    return {"OCL_ICD_VENDORS": str(vendors), "PRCL_DEVICE": "oclgrind",
            "OCLGRIND_DATA_RACES": "1"}


@pytest.fixture(scope="module")
def rusticl_env():
    if not any(Path(p).exists() for p in ("/etc/OpenCL/vendors/rusticl.icd",
                                          "/usr/lib/x86_64-linux-gnu/libRusticlOpenCL.so.1")):
        _missing("Mesa's Rusticl (mesa-opencl-icd) is not installed")
    return {"RUSTICL_ENABLE": "llvmpipe", "PRCL_DEVICE": "rusticl"}


def selftest_child(env, args, patch=""):
    """(report dict or None, Oclgrind report lines, stderr) of `prcl selftest --json ARGS`
    in a new process under ``env`` (the ICD loader reads its environment once per process)."""
    full = {k: v for k, v in os.environ.items() if k not in _CLEAN}
    full.update(env)
    p = subprocess.run([sys.executable, "-c", CHILD.format(patch=patch), *args], env=full,
                       capture_output=True, text=True, timeout=600)
    reports = [ln for ln in p.stderr.splitlines() if REPORT.search(ln)]
    try:
        report = json.loads(p.stdout)
    except ValueError:
        report = None
    assert report is not None or p.returncode != 0, p.stderr[-2000:]
    return report, reports, p.stderr


def failed_rows(report):
    return [r for r in report["rows"] if not r["ok"]]


@pytest.mark.parametrize("path", list(CASES))
def test_oclgrind_reports_nothing_and_matches(oclgrind_env, path):
    report, reports, stderr = selftest_child(oclgrind_env, ["--path", path])
    assert report is not None, stderr[-2000:]
    assert "Oclgrind" in report["device"]
    assert not reports, f"{len(reports)} Oclgrind report lines:\n" + "\n".join(reports[:40])
    assert report["ok"] and not failed_rows(report), failed_rows(report)


@pytest.mark.parametrize("path", list(CASES))
def test_rusticl_matches_the_reference(rusticl_env, path):
    report, _, stderr = selftest_child(rusticl_env, ["--path", path])
    assert report is not None, stderr[-2000:]
    assert "rusticl" in report["device"].lower()
    assert report["ok"], failed_rows(report)


def test_every_kernel_file_is_built_under_oclgrind(oclgrind_env):
    """One process, every path: the last row checks that each kernels/*.cl file was built."""
    report, reports, stderr = selftest_child(oclgrind_env, [])
    assert report is not None, stderr[-2000:]
    assert [r["path"] for r in report["rows"]] == list(CASES) + ["build.every-kernel-file"]
    assert not reports and report["ok"], (reports[:20], failed_rows(report))


def test_oclgrind_on_the_discrete_gpu_plan(oclgrind_env):
    """PRCL_LIMITS=cpu=0,wg=64: the kernels as planned for a GPU (node-per-work-item forms,
    explicit copies, no host-memory buffers), with an embedded GPU's work-group, checked."""
    env = dict(oclgrind_env, PRCL_LIMITS="cpu=0,wg=64,local=16K")
    report, reports, stderr = selftest_child(env, [])
    assert report is not None, stderr[-2000:]
    assert report["limits"]["unified"] == 0 and report["limits"]["wg"] == 64
    assert not reports and report["ok"], (reports[:20], failed_rows(report))


def test_oclgrind_sees_the_restored_map_bug(oclgrind_env):
    report, reports, _ = selftest_child(oclgrind_env, ["--path", "dense.min.blas"], MAP_BUG)
    assert any("mapped for writing" in ln for ln in reports), reports[:10]
    assert any("prcl_reduce" in ln for ln in reports)
    # the numbers are still right on a zero-copy simulator: only the check sees the bug
    assert report is not None and report["ok"]


def test_oclgrind_sees_a_racy_kernel(oclgrind_env):
    racy = broken_kernel(SEQ_LINE, "out[j] = prcl_seq_value(P, M, N, i, j);")
    _, reports, _ = selftest_child(oclgrind_env, ["--path", "seqconv"], racy)
    assert any("data race" in ln for ln in reports), reports[:10]


def test_rusticl_fails_a_broken_kernel(rusticl_env):
    wrong = broken_kernel(SEQ_LINE, SEQ_LINE.replace("= prcl", "= 0.5f * prcl"))
    report, _, _ = selftest_child(rusticl_env, ["--path", "seqconv", "--path", "delta"], wrong)
    assert report is not None and not report["ok"]
    assert [r["path"] for r in failed_rows(report)] == ["seqconv"]
