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
                          + ", ".join(e[0] for e in entries) + " (see `prcl devices`)")
    pspec, _, dspec = spec.partition(":")
    for e in sorted(entries, key=_rank, reverse=True):
        _, plat, dev = e
        ptext = f"{plat.name} {plat.vendor} {plat.version}".lower()
        dtext = f"{dev.name} {_type_name(dev)}".lower()
        if pspec.lower() in ptext and dspec.lower() in dtext:
            return e
    raise DeviceError(f"no OpenCL device matches {spec!r}; available: "
                      + ", ".join(f"{e[0]} {e[2].name}" for e in entries) + " (see `prcl devices`)")


def _select(device=None):
    cl = _cl()
    if isinstance(device, cl.Device):
        return device
    entries = _all_devices()
    if device is None:
        device = os.environ.get("PRCL_DEVICE") or os.environ.get("PYOPENCL_CTX") or None
    if device is None or device == "":
        return max(entries, key=_rank)[2]
    if not isinstance(device, str):
        raise DeviceError(f"device must be an id string like '0:0' or a pyopencl.Device, got {device!r}")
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
