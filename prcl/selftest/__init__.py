"""``prcl selftest``'s library part: run every kernel path of prcl on one OpenCL device against
the float64 reference and say, per path, whether it matched.

For the person who brings prcl to a new accelerator: :func:`run` takes a device (as every
``device=`` does; None: the default, PRCL_LIMITS applies), runs each case of
prcl.selftest.cases on a small problem (``size="small"``: 41 x 33; ``"tiny"``: 17 x 13, taken
by default on Oclgrind, a simulator that runs kernels ~1000x slower), times it and compares it
with ``backend="numpy"``. A path that raises (a kernel that does not build, a DeviceMemoryError
under emulated limits) is a failed row with the error's first line. A last row checks that
every kernels/*.cl file was built by some path. The report carries the device's limits
(prcl.limits) and renders as a table or JSON.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import asdict, dataclass, field

from ..device import get_handle, kernel_dir
from ..errors import PrclError
from ..validate import AsymmetryWarning
from .cases import CASES

#: (M, N) of each problem size
SIZES = {"small": (41, 33), "tiny": (17, 13)}


@dataclass
class Row:
    path: str
    max_error: float | None       # None: no numbers (the build-coverage row)
    ok: bool
    ms: float
    note: str = ""


@dataclass
class Report:
    device: str
    limits: dict
    limits_text: str
    size: tuple
    rows: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return bool(self.rows) and all(r.ok for r in self.rows)

    def as_dict(self) -> dict:
        out = asdict(self)
        out["ok"] = self.ok
        for r in out["rows"]:
            if r["max_error"] == float("inf"):
                r["max_error"] = None
        return out

    def table(self) -> str:
        width = max([len(r.path) for r in self.rows] + [4])
        lines = [f"device: {self.device}", f"limits: {self.limits_text}",
                 f"problem: {self.size[0]} x {self.size[1]} (every path vs the float64 reference)",
                 "", f"{'path':<{width}}  {'max error':>9}  {'result':<6}  {'ms':>8}"]
        for r in self.rows:
            err = "-" if r.max_error in (None, float("inf")) else f"{r.max_error:.2e}"
            lines.append(f"{r.path:<{width}}  {err:>9}  {'pass' if r.ok else 'FAIL':<6}  "
                         f"{r.ms:8.1f}" + (f"  {r.note}" if r.note else ""))
        failed = sum(not r.ok for r in self.rows)
        lines += ["", f"{len(self.rows) - failed} of {len(self.rows)} passed"
                  + (f"; {failed} FAILED" if failed else "")]
        return "\n".join(lines)


def default_size(handle) -> str:
    """``tiny`` on Oclgrind (a simulator: every work-item is interpreted), else ``small``."""
    return "tiny" if "oclgrind" in (handle.device.platform.name or "").lower() else "small"


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}"[:160]


def run_case(name: str, device, size, case=None) -> Row:
    """One row: case ``name`` (of CASES, or the given ``case`` function) on ``device``."""
    fn = CASES[name] if case is None else case
    t = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", AsymmetryWarning)
            check = fn(device, size)
    except (PrclError, ArithmeticError, ValueError, RuntimeError) as e:
        return Row(name, float("inf"), False, 1e3 * (time.perf_counter() - t), _first_line(e))
    ms = 1e3 * (time.perf_counter() - t)
    ok = check.passed()
    note = check.problem or ("" if ok else f"beyond the tolerance {check.tol:g} ({check.rule})")
    return Row(name, check.error(), ok, ms, note)


def built_files(handle) -> set:
    """The kernels/*.cl files built on this handle so far."""
    return {f for files, _opts in handle._programs for f in files}


def run(device=None, size: str | None = None, only=None, progress=None) -> Report:
    """Every case (or those named in ``only``) on ``device``; ``progress(row)`` after each."""
    handle = get_handle(device)
    size = size or default_size(handle)
    if size not in SIZES:
        raise PrclError(f"size must be one of {', '.join(SIZES)}, got {size!r}")
    names = list(CASES) if only is None else list(only)
    unknown = [n for n in names if n not in CASES]
    if unknown:
        raise PrclError(f"unknown selftest path(s) {', '.join(unknown)}; paths: {', '.join(CASES)}")
    dev = device if device is not None else handle.device
    report = Report(device=handle.description, limits=handle.limits.as_dict(),
                    limits_text=handle.limits.describe(), size=SIZES[size])
    for name in names:
        report.rows.append(run_case(name, dev, SIZES[size]))
        if progress is not None:
            progress(report.rows[-1])
    if only is None:
        missing = sorted(p.name for p in kernel_dir().glob("*.cl"))
        missing = [f for f in missing if f not in built_files(handle)]
        report.rows.append(Row("build.every-kernel-file", None, not missing, 0.0,
                               f"never built: {', '.join(missing)}" if missing else ""))
        if progress is not None:
            progress(report.rows[-1])
    return report
