"""OpenCL devices, contexts and the program cache.

A device is named by an id "P:D" (platform index : device index, the PYOPENCL_CTX form), by
substrings "platform[:device]" of the platform and device names (e.g. "portable:cpu",
"pocl 3.1", "nvidia"), or passed as a pyopencl.Device. With no id, ``PRCL_DEVICE`` and then
``PYOPENCL_CTX`` are read; failing those the best device found is taken: a GPU, else the
newest PoCL CPU device (Debian's PoCL 3.1 ran our kernels 2-3x faster than the 3.0 wheel).
"""
from __future__ import annotations

import hashlib
import os
import re
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

from .errors import BuildError, DeviceError

INSTALL_HINT = ("install an OpenCL driver: `pip install 'pyopencl[pocl]'` (PoCL CPU driver, no root) "
                "or `apt install pocl-opencl-icd` on Debian/Ubuntu")

_lock = threading.RLock()
_handles: dict = {}


def _cl():
    try:
        import pyopencl as cl
    except ImportError as e:  # pragma: no cover - exercised only without pyopencl
        raise DeviceError(f"pyopencl is not installed ({e}); {INSTALL_HINT}") from None
    return cl


def kernel_dir() -> Path:
    """Where the .cl files are: inside the installed package, else the source checkout."""
    here = Path(__file__).resolve().parent
    for cand in (here / "kernels", here.parent / "kernels"):
        if (cand / "update.cl").is_file():
            return cand
    raise DeviceError(f"the OpenCL kernel sources (update.cl, ...) were not found beside {here}")


def _platforms():
    cl = _cl()
    _icd["queried"] = True
    try:
        plats = cl.get_platforms()
    except cl.Error as e:
        raise DeviceError(f"no OpenCL platform found ({e}); {INSTALL_HINT}") from None
    if not plats:
        raise DeviceError(f"no OpenCL platform found; {INSTALL_HINT}")
    return plats


@dataclass(frozen=True)
class DeviceInfo:
    id: str
    platform: str
    name: str
    type: str
    version: str
    global_mem: int
    max_alloc: int
    compute_units: int
    default: bool = False

    def __str__(self):
        mark = " (default)" if self.default else ""
        return f"{self.id}  {self.type:<4} {self.name} — {self.platform}{mark}"


def _type_name(dev) -> str:
    cl = _cl()
    t = dev.type
    if t & cl.device_type.GPU:
        return "GPU"
    if t & cl.device_type.CPU:
        return "CPU"
    if t & cl.device_type.ACCELERATOR:
        return "ACC"
    return "OTHER"


def _all_devices():
    out = []
    for p_i, plat in enumerate(_platforms()):
        try:
            devs = plat.get_devices()
        except _cl().Error:
            continue
        if _icd["platforms"] is not None and p_i < len(_icd["platforms"]):
            p_i = _icd["platforms"][p_i]     # one ICD loaded: keep the ids of the full list
        for d_i, dev in enumerate(devs):
            out.append((f"{p_i}:{d_i}", plat, dev))
    if not out:
        raise DeviceError(f"OpenCL platforms exist but offer no device; {INSTALL_HINT}")
    return out


def _pocl_version(plat) -> tuple:
    m = re.search(r"PoCL (\d+)\.(\d+)", plat.version or "")
    if not m:
        return (0, 0, 0)
    rc = 0 if "-rc" in plat.version else 1      # a release beats its release candidate
    return (int(m.group(1)), int(m.group(2)), rc)


def _rank(entry):
    _, plat, dev = entry
    kind = _type_name(dev)
    return ({"GPU": 2, "ACC": 1}.get(kind, 0), _pocl_version(plat), dev.max_compute_units)


def _match(spec: str, entries):
    spec = spec.strip()
    if re.fullmatch(r"\d+(:\d+)?", spec):
        p, _, d = spec.partition(":")
        want = f"{p}:{d or 0}"
        for e in entries:
            if e[0] == want:
                return e
        raise DeviceError(f"unknown OpenCL device id {spec!r}; available: "
                          + ", ".join(e[0] for e in entries) + " (see `prcl devices`)" + _icd_note())
    pspec, _, dspec = spec.partition(":")
    for e in sorted(entries, key=_rank, reverse=True):
        _, plat, dev = e
        ptext = f"{plat.name} {plat.vendor} {plat.version}".lower()
        dtext = f"{dev.name} {_type_name(dev)}".lower()
        if pspec.lower() in ptext and dspec.lower() in dtext:
            return e
    raise DeviceError(f"no OpenCL device matches {spec!r}; available: "
                      + ", ".join(f"{e[0]} {e[2].name}" for e in entries) + " (see `prcl devices`)"
                      + _icd_note())


def _select(device=None):
    cl = _cl()
    if isinstance(device, cl.Device):
        return device
    if device is None:
        device = os.environ.get("PRCL_DEVICE") or os.environ.get("PYOPENCL_CTX") or None
    if device is not None and not isinstance(device, str):
        raise DeviceError(f"device must be an id string like '0:0' or a pyopencl.Device, got {device!r}")
    if os.environ.get(ICD_ENV, "").strip().lower() == "one":
        load_one_icd(device)                  # a no-op once the platforms were listed
    entries = _all_devices()
    if device is None or device == "":
        return max(entries, key=_rank)[2]
    return _match(device, entries)[2]


def devices():
    """The OpenCL devices usable here, with the ids that ``device=`` takes; the default is marked."""
    entries = _all_devices()
    try:
        default = _select(None)
    except DeviceError:
        default = None
    out = []
    for did, plat, dev in entries:
        out.append(DeviceInfo(id=did, platform=f"{plat.name} ({plat.version})", name=dev.name,
                              type=_type_name(dev), version=dev.version,
                              global_mem=int(dev.global_mem_size), max_alloc=int(dev.max_mem_alloc_size),
                              compute_units=int(dev.max_compute_units),
                              default=(dev == default)))
    return out


class Handle:
    """A context and in-order queue on one device, with its memoized programs."""

    def __init__(self, dev):
        cl = _cl()
        self.cl = cl
        self.device = dev
        self.context = cl.Context([dev])
        self.queue = cl.CommandQueue(self.context)
        self.is_cpu = bool(dev.type & cl.device_type.CPU)
        self._programs = {}

    @property
    def description(self) -> str:
        plat = self.device.platform
        version = (plat.version or "").split("  ")[0]
        return f"{self.device.name} [{plat.name}, {version}]"

    def program(self, files, defines: dict):
        """Build (once per context and options) the concatenation of the given kernel files."""
        # -w: PoCL prints "N warnings generated." on stderr for the (harmless) float16 ABI notes
        opts = tuple(f"-D{k}={v}" for k, v in sorted(defines.items())) + ("-cl-std=CL1.2", "-w")
        key = (tuple(files), opts)
        with _lock:
            prg = self._programs.get(key)
            if prg is None:
                kdir = kernel_dir()
                src = "\n".join((kdir / f).read_text() for f in files)
                try:
                    prg = self.cl.Program(self.context, src).build(options=list(opts))
                except self.cl.Error as e:
                    digest = hashlib.sha1(src.encode()).hexdigest()[:12]
                    path = Path(tempfile.gettempdir()) / f"prcl-build-failure-{digest}.cl"
                    path.write_text(src)
                    raise BuildError(
                        f"building {'+'.join(files)} for {self.device.name} failed.\n"
                        f"options: {' '.join(opts)}\nsource saved to: {path}\nbuild log:\n{e}"
                    ) from None
                self._programs[key] = prg
            return prg

    def kernel(self, files, name, defines: dict):
        # A fresh Kernel object per call site keeps argument state private to its user.
        return self.cl.Kernel(self.program(files, defines), name)

    def local_size(self, kernel, want: int, local_bytes_per_item: int = 0) -> int:
        """The largest power of two <= want that the device and the built kernel allow,
        including the __local memory the kernel needs per work-item."""
        cl = self.cl
        limit = min(int(self.device.max_work_group_size),
                    int(kernel.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE, self.device)))
        if local_bytes_per_item:
            used = int(kernel.get_work_group_info(cl.kernel_work_group_info.LOCAL_MEM_SIZE, self.device))
            limit = min(limit, max(1, (int(self.device.local_mem_size) - used) // local_bytes_per_item))
        size = 1
        while size * 2 <= min(want, limit):
            size *= 2
        return size


def get_handle(device=None) -> Handle:
    """The memoized Handle for a device id / pyopencl.Device / None (default selection)."""
    dev = _select(device)
    with _lock:
        h = _handles.get(dev.int_ptr)
        if h is None:
            h = Handle(dev)
            _handles[dev.int_ptr] = h
        return h


# --- Loading one ICD ------------------------------------------------------------------------
# The ICD loader (ocl-icd, bundled with pyopencl's wheels) maps every installed OpenCL driver
# at the first platform query: with Debian's PoCL and the PyPI wheel's both installed (libLLVM-15
# + libclang-cpp, and the wheel's libpocl) that is 22 MB of resident memory more than Debian's
# alone and 61 MB more than the wheel's alone (benchmarks/README.md). load_one_icd() (or
# PRCL_ICD=one, read at the first device
# choice) loads only the driver of the device prcl is going to use. Which driver library holds
# which platform is found once, in a subprocess that loads them all (the library is the file
# that maps the platform's ICD dispatch functions), and cached; the ids stay those of the full
# list (`prcl devices`, PYOPENCL_CTX, PRCL_DEVICE). The ICD loader reads its environment only
# once per process, so this works only before anything in the process listed the platforms,
# and afterwards only the loaded platform is visible to the process (pyopencl included).

#: ``one``: load only the OpenCL driver (ICD) of the chosen device; anything else: all of them.
ICD_ENV = "PRCL_ICD"
_ICD_LOADER_ENV = ("OCL_ICD_FILENAMES", "OCL_ICD_VENDORS")
_icd = {"queried": False, "platforms": None, "library": None}

_INVENTORY_CODE = r"""
import ctypes, json, pyopencl as cl
plats = cl.get_platforms()                  # loads every driver; then see where they are mapped
maps = []
with open("/proc/self/maps") as f:
    for line in f:
        parts = line.split()
        if len(parts) >= 6 and parts[5].startswith("/"):
            lo, hi = (int(x, 16) for x in parts[0].split("-"))
            maps.append((lo, hi, parts[5]))
def library(plat):
    disp = ctypes.c_void_p.from_address(plat.int_ptr).value      # KHR ICD: dispatch table first
    for k in range(1, 8):                                        # clGetPlatformInfo, ...
        fn = ctypes.c_void_p.from_address(disp + 8 * k).value
        for lo, hi, path in maps:
            if fn and lo <= fn < hi:
                return path
    return None
out = []
for plat in plats:
    devs = []
    for d in plat.get_devices():
        devs.append(dict(name=d.name, type=int(d.type), max_compute_units=int(d.max_compute_units)))
    out.append(dict(name=plat.name, vendor=plat.vendor, version=plat.version, library=library(plat),
                    devices=devs))
print("PRCL-ICD " + json.dumps(out))
"""


def _icd_note() -> str:
    if _icd["platforms"] is None:
        return ""
    return (f"; only the OpenCL driver {_icd['library']} is loaded in this process "
            f"({ICD_ENV}=one): unset {ICD_ENV} to use the others")


def _icd_files():
    """The .icd files the loader would read (system vendors directory, pyopencl's own)."""
    dirs = [os.environ.get("OPENCL_VENDOR_PATH") or "/etc/OpenCL/vendors"]
    try:
        import pyopencl
        dirs.append(str(Path(pyopencl.__file__).resolve().parent / ".libs"))
    except ImportError:   # pragma: no cover
        pass
    out = []
    for d in dirs:
        try:
            for f in sorted(Path(d).glob("*.icd")):
                st = f.stat()
                out.append((str(f), st.st_size, st.st_mtime_ns, f.read_text(errors="replace").strip()))
        except OSError:
            continue
    return out


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "prcl"


def icd_inventory(refresh: bool = False):
    """[(id, platform, device, library)] of the full platform list, from a subprocess (cached
    per set of installed .icd files and driver libraries), or None where it cannot be found."""
    import json
    import subprocess
    import sys
    from types import SimpleNamespace
    files = _icd_files()
    key_src = repr((sys.executable, files, sorted(os.environ.get(k, "") for k in _ICD_LOADER_ENV)))
    key = hashlib.sha1(key_src.encode()).hexdigest()[:16]
    cache = _cache_dir() / f"icd-{key}.json"
    data = None
    if not refresh:
        try:
            data = json.loads(cache.read_text())
            for plat in data:                 # a driver library replaced since: look again
                lib = plat.get("library")
                if lib and os.stat(lib).st_mtime_ns != plat.get("library_mtime"):
                    data = None
                    break
        except (OSError, ValueError, TypeError, AttributeError):
            data = None
    if data is None:
        env = {k: v for k, v in os.environ.items() if k not in _ICD_LOADER_ENV}
        try:
            p = subprocess.run([sys.executable, "-c", _INVENTORY_CODE], capture_output=True,
                               text=True, timeout=120, env=env)
        except (OSError, subprocess.SubprocessError):
            return None
        line = next((ln for ln in p.stdout.splitlines() if ln.startswith("PRCL-ICD ")), None)
        if p.returncode != 0 or line is None:
            return None
        data = json.loads(line[len("PRCL-ICD "):])
        for plat in data:
            try:
                plat["library_mtime"] = os.stat(plat["library"]).st_mtime_ns if plat["library"] else None
            except OSError:
                plat["library"] = None
        try:
            cache.parent.mkdir(parents=True, exist_ok=True)
            tmp = cache.with_suffix(f".tmp{os.getpid()}")
            tmp.write_text(json.dumps(data))
            os.replace(tmp, cache)
        except OSError:
            pass                               # no cache: look again next time
    out = []
    for p_i, plat in enumerate(data):
        pl = SimpleNamespace(name=plat["name"], vendor=plat["vendor"], version=plat["version"])
        for d_i, dev in enumerate(plat["devices"]):
            out.append((f"{p_i}:{d_i}", pl, SimpleNamespace(**dev), plat["library"]))
    return out


def load_one_icd(device=None) -> bool:
    """Make the process load only the OpenCL driver that holds the device prcl would choose
    for ``device`` (an id, a name substring or None: PRCL_DEVICE / PYOPENCL_CTX / the best).

    Must run before anything in the process lists the OpenCL platforms; afterwards only that
    driver's platforms are visible to the process, with the ids of the full list. Returns True
    where only that driver is loaded; False (nothing changed) where the platforms were already
    listed, the user set OCL_ICD_FILENAMES / OCL_ICD_VENDORS, or the driver library could not
    be told apart. Raises DeviceError for a device that does not exist.
    """
    cl = _cl()
    with _lock:
        if _icd["queried"]:
            return _icd["platforms"] is not None
        if any(os.environ.get(k) for k in _ICD_LOADER_ENV):
            return False
        inv = icd_inventory()
        if not inv:
            return False
        entries = [e[:3] for e in inv]
        if device is None:
            device = os.environ.get("PRCL_DEVICE") or os.environ.get("PYOPENCL_CTX") or None
        chosen = max(entries, key=_rank) if not device else _match(str(device), entries)
        lib = inv[entries.index(chosen)][3]
        if not lib:
            return False
        keep = sorted({int(e[0].split(":")[0]) for e in inv if e[3] == lib})
        want = [(inv[i][1].name, inv[i][1].version) for i in
                sorted({next(j for j, e in enumerate(inv) if e[0].startswith(f"{p}:")) for p in keep})]
        saved = {k: os.environ.get(k) for k in _ICD_LOADER_ENV}
        os.environ["OCL_ICD_FILENAMES"] = lib
        # a vendors path that does not exist: the loader then reads no .icd file at all
        os.environ["OCL_ICD_VENDORS"] = os.path.join(tempfile.gettempdir(), f"prcl-no-icd-{os.getpid()}")
        try:
            plats = _platforms()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        got = [(p.name, p.version) for p in plats]
        if got == want:
            _icd["platforms"], _icd["library"] = keep, lib
            return True
        return False          # the loader did something else (or was initialised already)
