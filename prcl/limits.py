"""The device facts prcl sizes its work by, read once per handle, and their emulation: prcl
reads five facts of a device: the largest work-group (``wg``: CL_DEVICE_MAX_WORK_GROUP_SIZE),
the __local memory (``local``), the largest single buffer (``alloc``: CL_DEVICE_MAX_MEM_ALLOC_SIZE),
the device memory (``global``) and whether its buffers live in host memory (``unified``: then
maps are zero-copy, buffers are allocated with ALLOC_HOST_PTR and the dense `mul` reducer
defaults to the host BLAS on mapped buffers; else every upload and read-back is an explicit
copy, the discrete-device path). ``unified`` is true on CPU devices (what prcl always did: the
driver's CL_DEVICE_HOST_UNIFIED_MEMORY is not trusted, Oclgrind reports 0 and Rusticl 1). Each
fact can be lowered, never raised, to emulate a smaller device on a big one: the
environment variable ``PRCL_LIMITS`` (read when a handle is made, so a new value gives a new
handle) or ``get_handle(device, limits=...)`` take ``"wg=64,local=16K,alloc=128M"``-style
text (sizes with K / M / G suffixes, powers of 1024) or a dict. ``unified=0`` forces the
discrete-device path on a CPU device; ``cpu=0`` also plans the kernels as for a GPU (the
node-per-work-item kernel forms, larger work-groups) and implies ``unified=0``. A value at or
above the device's changes nothing (one setting serves several devices); ``emulated`` names
the facts actually lowered.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, replace

from .errors import InputError

#: The environment variable of the emulated limits.
LIMITS_ENV = "PRCL_LIMITS"
#: Short names (PRCL_LIMITS keys) -> DeviceLimits fields.
KEYS = {"wg": "max_work_group", "local": "local_mem", "alloc": "max_alloc",
        "global": "global_mem", "unified": "unified", "cpu": "cpu"}
_UNITS = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30}


@dataclass(frozen=True)
class DeviceLimits:
    """What prcl may use of one device (bytes, work-items); ``emulated``: the keys lowered."""
    max_work_group: int
    local_mem: int
    max_alloc: int
    global_mem: int
    unified: bool
    cpu: bool
    emulated: tuple = ()

    def as_dict(self) -> dict:
        return {k: int(getattr(self, f)) for k, f in KEYS.items()} | {"emulated": list(self.emulated)}

    def describe(self) -> str:
        """One line: 'wg 4096, local 1280 KiB, alloc 8.00 GiB, global 21.54 GiB, unified'."""
        def size(b):
            return f"{b / 2**30:.2f} GiB" if b >= 2**30 else (
                f"{b / 2**20:.0f} MiB" if b >= 2**20 else f"{b / 2**10:.0f} KiB")
        text = (f"wg {self.max_work_group}, local {size(self.local_mem)}, alloc "
                f"{size(self.max_alloc)}, global {size(self.global_mem)}, "
                f"{'unified host memory' if self.unified else 'discrete (explicit copies)'}"
                f"{'' if self.cpu else ', planned as a GPU'}")
        if self.emulated:
            text += f" (emulated: {', '.join(self.emulated)})"
        return text


def _value(key: str, text: str) -> int:
    m = re.fullmatch(r"\s*(\d+)\s*([KMG]?)(?:i?B)?\s*", str(text), re.I)
    if not m:
        raise InputError(f"{LIMITS_ENV}: {key}={text!r} is not a count or size (e.g. 64, 16K, 128M)")
    value = int(m.group(1)) * _UNITS[m.group(2).upper()]
    if key in ("unified", "cpu") and value not in (0, 1):
        raise InputError(f"{LIMITS_ENV}: {key} must be 0 or 1, got {text!r}")
    if key not in ("unified", "cpu") and value < 1:
        raise InputError(f"{LIMITS_ENV}: {key} must be >= 1, got {text!r}")
    return value


def parse_limits(spec) -> dict:
    """{key: int} of a "wg=64,local=16K" text or a dict with KEYS keys; None or "" -> {}."""
    if spec is None:
        return {}
    if isinstance(spec, dict):
        items = list(spec.items())
    elif isinstance(spec, str):
        items = []
        for part in filter(None, (p.strip() for p in spec.split(","))):
            key, eq, val = part.partition("=")
            if not eq:
                raise InputError(f"{LIMITS_ENV}: {part!r} is not key=value (keys: {', '.join(KEYS)})")
            items.append((key.strip(), val))
    else:
        raise InputError(f"limits must be a 'wg=64,local=16K' string or a dict, got {spec!r}")
    out = {}
    for key, val in items:
        key = str(key).lower()
        if key not in KEYS:
            raise InputError(f"{LIMITS_ENV}: unknown key {key!r} (keys: {', '.join(KEYS)})")
        out[key] = _value(key, val)
    return out


def device_limits(dev, is_cpu: bool, spec=None) -> DeviceLimits:
    """The DeviceLimits of a pyopencl device, lowered by ``spec`` (parse_limits; None: the
    environment's PRCL_LIMITS)."""
    base = DeviceLimits(max_work_group=int(dev.max_work_group_size),
                        local_mem=int(dev.local_mem_size), max_alloc=int(dev.max_mem_alloc_size),
                        global_mem=int(dev.global_mem_size), unified=bool(is_cpu), cpu=bool(is_cpu))
    want = parse_limits(os.environ.get(LIMITS_ENV) if spec is None else spec)
    if want.get("cpu") == 0:
        want.setdefault("unified", 0)
        if want["unified"]:
            raise InputError(f"{LIMITS_ENV}: cpu=0 plans the device as a GPU: unified=1 cannot go with it")
    changes = {}
    for key, value in want.items():
        field = KEYS[key]
        have = int(getattr(base, field))
        if value < have:            # a value at or above the device's changes nothing
            changes[field] = bool(value) if key in ("unified", "cpu") else value
    emulated = tuple(k for k, f in KEYS.items() if f in changes)
    return replace(base, **changes, emulated=emulated)
