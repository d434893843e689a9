"""OpenCL devices, contexts, the program cache and the typed kernel launcher (base layer).

Kernel sources live in kernels/, one .cl file per module that launches it; shared device code
is in headers (seqlines.h, groupmax.h, vector.h) that a .cl file pulls in with
``#include "name.h"``, resolved here once per program (:func:`kernel_source`). A
:class:`Kernel` is a built kernel with its scalar argument types declared once (pyopencl's
``set_scalar_arg_dtypes``) and its work-group size taken from the device; it rounds the grid.

A device is named by an id "P:D" (platform index : device index, the PYOPENCL_CTX form), by
substrings "platform[:device]" of the platform and device names (e.g. "portable:cpu",
"pocl 3.1", "nvidia"), or passed as a pyopencl.Device. With no id, ``PRCL_DEVICE`` and then
``PYOPENCL_CTX`` are read; failing those the best device found is taken: a GPU, else the
newest PoCL CPU device (Debian's PoCL 3.1 ran our kernels 2-3x faster than the 3.0 wheel).

:func:`one_driver_env` gives the environment in which a new process loads only the OpenCL
driver of one device (less resident memory; `prcl devices --env ID` prints it for a shell; the
ICD loader's part is prcl.drivers). A handle's device facts (work-group, local memory, buffer
sizes, host-unified memory) are its :class:`prcl.limits.DeviceLimits`, lowered by
``PRCL_LIMITS`` to emulate a smaller device.
"""
from __future__ import annotations

import hashlib
import os
import re
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .drivers import (INSTALL_HINT, LOADER_ENV, NO_VENDORS, _cl, _platform_identity,  # noqa: F401
                      driver_libraries, loader_note, loader_restriction, pick_driver,
                      probe_drivers, restricted_env)
from .errors import BuildError, DeviceError
from .limits import DeviceLimits, device_limits, parse_limits

_lock = threading.RLock()
_handles: dict = {}


def kernel_dir() -> Path:
    """Where the .cl files are: inside the installed package, else the source checkout."""
    here = Path(__file__).resolve().parent
    for cand in (here / "kernels", here.parent / "kernels"):
        if (cand / "update.cl").is_file():
            return cand
    raise DeviceError(f"the OpenCL kernel sources (update.cl, ...) were not found beside {here}")


_INCLUDE = re.compile(r'^[ \t]*#[ \t]*include[ \t]+"([A-Za-z0-9_.]+)"[ \t]*$', re.M)


def kernel_source(name: str, _seen=None) -> str:
    """The text of kernels/<name> with each ``#include "x.h"`` replaced by that header's text
    (recursively; a header already included in this program becomes an empty line)."""
    seen = set() if _seen is None else _seen
    path = kernel_dir() / name
    try:
        text = path.read_text()
    except OSError as e:
        raise DeviceError(f"kernel source {name} cannot be read ({e})") from None

    def include(m):
        header = m.group(1)
        if header in seen:
            return ""
        seen.add(header)
        return kernel_source(header, seen)
    return _INCLUDE.sub(include, text)


#: Kernel argument types, as Kernel(args=...) names them: b = a buffer (or __local memory),
#: i = int, l = long, f = float.
ARG_TYPES = {"b": None, "i": "int32", "l": "int64", "f": "float32"}


class Kernel:
    """One kernel of a kernels/ file built for a handle, its argument types declared once
    (``args``: one letter of ARG_TYPES per argument, e.g. "iibbf") and its work-group size the
    largest power of two <= ``want`` that the device allows (with ``local_bytes_per_item`` of
    __local memory per work-item; ``want=None``: the driver chooses). Calling it launches over
    ``items`` work-items ((n0,) or (n0, n1)): the work-group lies along dimension ``axis`` (0
    by default) and that dimension is rounded up to whole work-groups here, nowhere else."""

    def __init__(self, handle, file: str, name: str, defines: dict, args: str, want: int | None = 64,
                 local_bytes_per_item: int = 0, axis: int = 0):
        self.h, self.axis = handle, axis
        self.name = name
        self.kernel = handle.kernel(file, name, defines)
        try:
            types = [None if ARG_TYPES[c] is None else np.dtype(ARG_TYPES[c]) for c in args]
        except KeyError as e:
            raise ValueError(f"{name}: unknown argument type {e} in {args!r}") from None
        if len(types) != self.kernel.num_args:
            raise ValueError(f"{name} takes {self.kernel.num_args} arguments, args names {len(types)}")
        self.kernel.set_scalar_arg_dtypes(types)
        self.local = None if want is None else handle.local_size(self.kernel, want,
                                                                 local_bytes_per_item)

    def grid(self, items, local=None):
        """(global, local) for ``items`` work-items: dimension ``axis`` rounded up to whole
        work-groups of ``local`` (default self.local) items; (items, None) for want=None; a
        tuple ``local`` (e.g. square tiles) rounds every dimension to its own size."""
        items = tuple(int(n) for n in items)
        size = self.local if local is None else local
        if size is None:
            return items, None
        if isinstance(size, tuple):              # an explicit local size per dimension
            return tuple(-(-n // s) * s for n, s in zip(items, size)), size
        a = self.axis
        g = items[:a] + (-(-items[a] // size) * size,) + items[a + 1:]
        return g, tuple(size if k == a else 1 for k in range(len(items)))

    def __call__(self, items, *args, local=None, wait_for=None):
        g, l = self.grid(items, local)
        return self.kernel(self.h.queue, g, l, *args, wait_for=wait_for)


def _platforms():
    cl = _cl()
    try:
        plats = cl.get_platforms()
    except cl.Error as e:
        raise DeviceError(f"no OpenCL platform found ({e}); {INSTALL_HINT}{loader_note()}") from None
    if not plats:
        raise DeviceError(f"no OpenCL platform found; {INSTALL_HINT}{loader_note()}")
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
    kinds = (cl.device_type.GPU, cl.device_type.CPU, cl.device_type.ACCELERATOR)
    if sum(bool(t & k) for k in kinds) > 1:
        return "OTHER"        # Oclgrind's simulator claims every type: never the default GPU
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
        raise DeviceError(f"OpenCL platforms exist but offer no device; {INSTALL_HINT}{loader_note()}")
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
                          + ", ".join(e[0] for e in entries) + " (see `prcl devices`)" + loader_note())
    pspec, _, dspec = spec.partition(":")
    for e in sorted(entries, key=_rank, reverse=True):
        _, plat, dev = e
        ptext = f"{plat.name} {plat.vendor} {plat.version}".lower()
        dtext = f"{dev.name} {_type_name(dev)}".lower()
        if pspec.lower() in ptext and dspec.lower() in dtext:
            return e
    raise DeviceError(f"no OpenCL device matches {spec!r}; available: "
                      + ", ".join(f"{e[0]} {e[2].name}" for e in entries) + " (see `prcl devices`)"
                      + loader_note())


def _select(device=None):
    cl = _cl()
    if isinstance(device, cl.Device):
        return device
    if device is None:
        device = os.environ.get("PRCL_DEVICE") or os.environ.get("PYOPENCL_CTX") or None
    if device is not None and not isinstance(device, str):
        raise DeviceError(f"device must be an id string like '0:0' or a pyopencl.Device, got {device!r}")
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
    """A context and in-order queue on one device, with its memoized programs and the device
    facts prcl may use (``limits``, prcl.limits: possibly emulated below the device's)."""

    def __init__(self, dev, limits=None):
        cl = _cl()
        self.cl = cl
        self.device = dev
        self.context = cl.Context([dev])
        self.queue = cl.CommandQueue(self.context)
        self.limits: DeviceLimits = device_limits(dev, bool(dev.type & cl.device_type.CPU), limits)
        #: plan kernels as for a CPU (vector widths, small work-groups); cpu=0 in the limits
        #: plans a CPU device like a GPU
        self.is_cpu = self.limits.cpu
        #: buffers in host memory: zero-copy maps, ALLOC_HOST_PTR, the host-BLAS default;
        #: False: the discrete-device path (explicit copies)
        self.unified = self.limits.unified
        #: PoCL compiles with clang: its builtins (e.g. __builtin_prefetch) are available
        self.is_pocl = "portable computing language" in (dev.platform.name or "").lower()
        self._programs = {}

    @property
    def description(self) -> str:
        plat = self.device.platform
        version = (plat.version or "").split("  ")[0]
        return f"{self.device.name} [{plat.name}, {version}]"

    def program(self, files, defines: dict):
        """Build (once per context and options) a kernel file (or the concatenation of several),
        its #include headers resolved (kernel_source)."""
        if isinstance(files, str):
            files = (files,)
        # -w: PoCL prints "N warnings generated." on stderr for the (harmless) float16 ABI notes
        opts = tuple(f"-D{k}={v}" for k, v in sorted(defines.items())) + ("-cl-std=CL1.2", "-w")
        key = (tuple(files), opts)
        with _lock:
            prg = self._programs.get(key)
            if prg is None:
                seen = set()
                src = "\n".join(kernel_source(f, seen) for f in files)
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
        """A fresh pyopencl Kernel (its argument state private to its user); see Kernel for
        the typed launcher the engines use."""
        return self.cl.Kernel(self.program(files, defines), name)

    def launcher(self, file: str, name: str, defines: dict, args: str, want: int | None = 64,
                 local_bytes_per_item: int = 0, axis: int = 0) -> "Kernel":
        """Kernel(self, ...): the typed launcher of one kernel."""
        return Kernel(self, file, name, defines, args, want, local_bytes_per_item, axis)

    def local_size(self, kernel, want: int, local_bytes_per_item: int = 0) -> int:
        """The largest power of two <= want that the device and the built kernel allow,
        including the __local memory the kernel needs per work-item."""
        cl = self.cl
        limit = min(self.limits.max_work_group,
                    int(kernel.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE, self.device)))
        if local_bytes_per_item:
            used = int(kernel.get_work_group_info(cl.kernel_work_group_info.LOCAL_MEM_SIZE, self.device))
            limit = min(limit, max(1, (self.limits.local_mem - used) // local_bytes_per_item))
        size = 1
        while size * 2 <= min(want, limit):
            size *= 2
        return size


def get_handle(device=None, limits=None) -> Handle:
    """The memoized Handle for a device id / pyopencl.Device / None (default selection), with
    ``limits`` (prcl.limits.parse_limits; None: the environment's PRCL_LIMITS) applied."""
    dev = _select(device)
    spec = parse_limits(os.environ.get("PRCL_LIMITS") if limits is None else limits)
    key = (dev.int_ptr, tuple(sorted(spec.items())))
    with _lock:
        h = _handles.get(key)
        if h is None:
            h = Handle(dev, spec)
            _handles[key] = h
        return h


def one_driver_env(device=None, timeout: float = 120.0) -> dict:
    """The environment variables that make a NEW process load only the OpenCL driver of
    ``device`` and use that device there::

        {"OCL_ICD_FILENAMES": <driver library>, "OCL_ICD_VENDORS": NO_VENDORS,
         "PRCL_DEVICE": <the device's id in that process>}

    ``device`` as get_handle takes it (an id of this process's list, `prcl devices`; a name
    substring; a pyopencl.Device; None: the default). In the new process only that driver's
    platforms exist, so ids are renumbered (PRCL_DEVICE carries the new one) and other devices
    are unknown there (their errors say that the loader is restricted). Verified, not inferred:
    each candidate library (driver_libraries) is listed by a probe subprocess under exactly
    this environment, and the one that lists the device's platform (same name, vendor, version
    and devices) is taken; none or several is a DeviceError. The probes inherit this process's
    environment (POCL_DEVICES, CUDA_VISIBLE_DEVICES, ...): apply the result on top of it. This
    process is not changed. Saves the resident memory of the other drivers (prcl's peak RSS).
    """
    dev = _select(device)
    plats = _platforms()
    entry = next(e for e in _all_devices() if e[2] == dev)
    p_i, d_i = (int(x) for x in entry[0].split(":"))
    idents = [_platform_identity(p) for p in plats]
    target = idents[p_i]
    occurrence = sum(1 for x in idents[:p_i] if x == target)
    lib, new_p = pick_driver(target, occurrence, probe_drivers(driver_libraries(), timeout=timeout),
                             what=f"device {entry[0]} ({dev.name})")
    return dict(restricted_env(lib), PRCL_DEVICE=f"{new_p}:{d_i}")
