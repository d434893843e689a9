"""The OpenCL ICD loader and its drivers: pyopencl behind a clear error, and the environment
that gives a new process one driver only. :func:`_cl` imports pyopencl (a DeviceError naming
the fix where it is missing). The ICD loader (ocl-icd, bundled with pyopencl's wheels) opens
every installed OpenCL driver at the first platform query of a process; :func:`driver_libraries`,
:func:`probe_drivers` and :func:`pick_driver` find which driver library offers a platform, by
listing each library alone in a subprocess, for prcl.device.one_driver_env (`prcl devices --env
ID`). :func:`loader_note` is the note device errors end with while the environment restricts
the loader.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from .errors import DeviceError

INSTALL_HINT = ("install an OpenCL driver: `pip install 'pyopencl[pocl]'` (PoCL CPU driver, no root) "
                "or `apt install pocl-opencl-icd` on Debian/Ubuntu")


def _cl():
    try:
        import pyopencl as cl
    except ImportError as e:  # pragma: no cover - exercised only without pyopencl
        raise DeviceError(f"pyopencl is not installed ({e}); {INSTALL_HINT}") from None
    return cl



# --- One OpenCL driver for a new process ------------------------------------------------------
# The ICD loader (ocl-icd, bundled with pyopencl's wheels) opens every installed OpenCL driver
# at the first platform query of a process: with Debian's PoCL and the PyPI wheel's both
# installed that is 22 MB of resident memory more than Debian's alone and 61 MB more than the
# wheel's alone (benchmarks/README.md). The loader reads its environment once, at that first
# query, and then shows the process only what it loaded, so the restriction is for a NEW
# process: one_driver_env(device) returns the environment that makes a new process load only
# the driver of that device (and choose it there); `prcl devices --env ID` prints it for a
# shell. Which library offers the device is not inferred: every candidate library is listed
# by a probe subprocess under exactly the environment returned, and the device's platform must
# be among what that probe lists, in one library only. Nothing is cached.

#: The restricted environment's OCL_ICD_VENDORS: a path that cannot exist (below a character
#: device), so the loader reads no .icd file at all (ocl-icd then tries it as a library name,
#: which fails too). Measured with the pyopencl wheel's patched ocl-icd: an existing empty
#: folder still leaves the wheel's own PoCL, which it finds through PYOPENCL_HOME; a missing
#: path leaves only what OCL_ICD_FILENAMES names.
NO_VENDORS = "/dev/null/prcl-no-icd-vendors"
#: The ICD loader's variables that one_driver_env sets (and whose presence loader_note reports).
LOADER_ENV = ("OCL_ICD_FILENAMES", "OCL_ICD_VENDORS")

_PROBE_CODE = r"""
import json
import pyopencl as cl
try:
    plats = cl.get_platforms()
except cl.Error:                       # PLATFORM_NOT_FOUND_KHR: the library offers none
    plats = []
out = []
for p in plats:
    try:
        devs = p.get_devices()
    except cl.Error:                   # a platform without devices
        devs = []
    out.append([p.name, p.vendor, p.version,
                [[d.name, int(d.type), int(d.max_compute_units)] for d in devs]])
print("PRCL-PROBE " + json.dumps(out))
"""


def loader_restriction() -> str:
    """'OCL_ICD_FILENAMES=... OCL_ICD_VENDORS=...' where this process's environment sets them
    (the ICD loader then offers only some drivers), else ''."""
    return " ".join(f"{k}={os.environ[k]}" for k in LOADER_ENV if os.environ.get(k))


def loader_note() -> str:
    """The note device errors end with while the ICD loader is restricted by the environment."""
    what = loader_restriction()
    if not what:
        return ""
    return (f"; note: the OpenCL ICD loader is restricted by {what} (e.g. from `prcl devices "
            f"--env`): unset {' '.join(LOADER_ENV)} (and PRCL_DEVICE) to use every installed driver")


def _platform_identity(plat):
    """[name, vendor, version, [[device name, type, compute units], ...]]: what a probe lists."""
    cl = _cl()
    try:
        devs = plat.get_devices()
    except cl.Error:
        devs = []
    return [plat.name, plat.vendor, plat.version,
            [[d.name, int(d.type), int(d.max_compute_units)] for d in devs]]


def driver_libraries() -> list:
    """The OpenCL driver libraries an ICD loader could open here, in the loader's order:
    the entries of OCL_ICD_FILENAMES; the Library line of each .icd file in OCL_ICD_VENDORS
    (else OPENCL_VENDOR_PATH, else /etc/OpenCL/vendors); pyopencl's own driver (its wheel's
    pyopencl/.libs/*.icd, resolved in that folder). Candidates only: one_driver_env probes them."""
    out = [x.strip() for x in os.environ.get("OCL_ICD_FILENAMES", "").split(":") if x.strip()]
    vendors = (os.environ.get("OCL_ICD_VENDORS") or os.environ.get("OPENCL_VENDOR_PATH")
               or "/etc/OpenCL/vendors")
    folders = [(Path(vendors), False)]
    try:
        folders.append((Path(_cl().__file__).resolve().parent / ".libs", True))
    except DeviceError:   # pragma: no cover - pyopencl missing
        pass
    for folder, local in folders:
        try:
            files = sorted(folder.glob("*.icd")) if folder.is_dir() else []
        except OSError:
            files = []
        for f in files:
            try:
                lib = next((ln.strip() for ln in f.read_text(errors="replace").splitlines()
                            if ln.strip()), "")
            except OSError:
                continue
            if lib and local and not os.path.isabs(lib) and (folder / lib).is_file():
                lib = str(folder / lib)
            if lib:
                out.append(lib)
    seen, unique = set(), []
    for lib in out:                  # a file named twice (a bare soname is not resolved)
        key = os.path.realpath(lib) if "/" in lib else lib
        if key not in seen:
            seen.add(key)
            unique.append(lib)
    return unique


def restricted_env(library: str) -> dict:
    """The ICD loader's environment that offers a new process only ``library``."""
    return {"OCL_ICD_FILENAMES": library, "OCL_ICD_VENDORS": NO_VENDORS}


def probe_drivers(libraries=None, timeout: float = 120.0) -> dict:
    """{library: its platforms as _platform_identity lists, or a str saying why the probe
    failed}, each listed by a subprocess (in parallel) under restricted_env(library) on top of
    this process's environment (POCL_DEVICES, CUDA_VISIBLE_DEVICES... apply as here)."""
    libs = driver_libraries() if libraries is None else list(libraries)
    out, procs = {}, {}
    for lib in libs:
        env = dict(os.environ, **restricted_env(lib))
        try:
            procs[lib] = subprocess.Popen([sys.executable, "-c", _PROBE_CODE], env=env, text=True,
                                          stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        except OSError as e:
            out[lib] = f"the probe did not start ({e})"
    deadline = time.monotonic() + timeout
    for lib, p in procs.items():
        try:
            stdout, stderr = p.communicate(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate()
            out[lib] = f"the probe timed out after {timeout:g} s"
            continue
        line = next((ln for ln in stdout.splitlines() if ln.startswith("PRCL-PROBE ")), None)
        if p.returncode != 0 or line is None:
            tail = (stderr.strip().splitlines() or [""])[-1][:200]
            out[lib] = f"the probe failed (exit {p.returncode}{': ' + tail if tail else ''})"
        else:
            out[lib] = json.loads(line[len("PRCL-PROBE "):])
    return {lib: out[lib] for lib in libs}


def _describe_probe(result) -> str:
    if isinstance(result, str):
        return result
    if not result:
        return "no OpenCL platform"
    return ", ".join(f"{p[0]} ({p[2].split('  ')[0]}, {len(p[3])} device{'s' * (len(p[3]) != 1)})"
                     for p in result)


def pick_driver(target, occurrence: int, probes: dict, what: str = "the device"):
    """(library, platform index under restricted_env(library)) of the platform ``target`` (a
    _platform_identity list), the ``occurrence``-th of that identity in the full list, from
    probe_drivers() results. DeviceError where no library or more than one offers it."""
    offers = {}
    for lib, plats in probes.items():
        if isinstance(plats, list):
            idx = [i for i, p in enumerate(plats) if p == target]
            if idx:
                offers[lib] = idx
    report = "; ".join(f"{lib}: {_describe_probe(r)}" for lib, r in probes.items()) or "none found"
    if not offers:
        raise DeviceError(f"no OpenCL driver library offers {what} ({target[0]}, "
                          f"{target[2].split('  ')[0]}) on its own, so no environment restricts a "
                          f"process to its driver; libraries probed: {report}")
    if len(offers) > 1:
        raise DeviceError(f"more than one OpenCL driver library offers {what} ({target[0]}, "
                          f"{target[2].split('  ')[0]}): {', '.join(offers)}; set "
                          f"OCL_ICD_FILENAMES=<library> OCL_ICD_VENDORS={NO_VENDORS} by hand")
    (lib, idx), = offers.items()
    if occurrence >= len(idx):
        raise DeviceError(f"{lib} offers {len(idx)} platform(s) like that of {what} but the "
                          f"full list has more; libraries probed: {report}")
    return lib, idx[occurrence]
