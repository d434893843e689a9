"""Keyword launches of the online kernels and the device buffers they use.

A kernel's argument names and types are declared once, in its C prototype in kernels/: a
:class:`Launcher` reads them from there (:func:`signature`), builds a typed
prcl.device.Kernel (scalar types set once, the work-group size from the device, the grid
rounded there) and is called with keyword arguments named as in the prototype, so a wrong
order cannot pass silently: a missing or unknown name is a TypeError.
"""
from __future__ import annotations

import re

import numpy as np

from ..device import Kernel, kernel_source
from ..memory import _alloc

_COMMENT = re.compile(r"/\*.*?\*/|//[^\n]*", re.S)
_PROTOTYPE = re.compile(r"__kernel\s+void\s+(\w+)\s*\(([^)]*)\)")
#: C scalar types of kernel arguments -> prcl.device.ARG_TYPES letters (pointers and __local
#: memory are "b")
_SCALARS = {"int": "i", "float": "f", "long": "l"}


def signature(file: str, name: str) -> tuple:
    """((argument name, ARG_TYPES letter, is __local), ...) of kernel ``name`` in
    kernels/``file``, as its prototype declares them."""
    text = _COMMENT.sub(" ", kernel_source(file))
    for m in _PROTOTYPE.finditer(text):
        if m.group(1) != name:
            continue
        out = []
        for param in m.group(2).split(","):
            words = param.replace("*", " * ").split()
            if "*" in words:
                letter = "b"
            elif len(words) >= 2 and words[-2] in _SCALARS:
                letter = _SCALARS[words[-2]]
            else:
                raise ValueError(f"{file}: {name}: argument {param.strip()!r} has no known type")
            out.append((words[-1], letter, "__local" in words))
        return tuple(out)
    raise ValueError(f"{file} has no kernel {name}")


class Launcher:
    """A prcl.device.Kernel of kernels/``file`` called as ``launcher(items, name=value, ...)``
    with every argument of its prototype by name (:meth:`build` makes the Kernel from the
    prototype's types; a Kernel made elsewhere, e.g. by the module that owns its file, is
    wrapped as it is)."""

    def __init__(self, kernel: Kernel, file: str):
        self.kernel, self.name = kernel, kernel.name
        self.sig = signature(file, kernel.name)
        self.names = tuple(n for n, _, _ in self.sig)
        if len(self.names) != kernel.kernel.num_args:
            raise ValueError(f"{file}: {kernel.name} takes {kernel.kernel.num_args} arguments, "
                             f"its prototype names {len(self.names)}")
        self.local = kernel.local

    @classmethod
    def build(cls, handle, file: str, name: str, defines: dict, want: int = 64,
              local_bytes_per_item: int = 0) -> "Launcher":
        letters = "".join(letter for _, letter, _ in signature(file, name))
        return cls(handle.launcher(file, name, defines, letters, want, local_bytes_per_item), file)

    def __call__(self, items, **args):
        try:
            values = [args.pop(n) for n in self.names]
        except KeyError as e:
            raise TypeError(f"{self.name}: argument {e} missing") from None
        if args:
            raise TypeError(f"{self.name} has no argument(s) {', '.join(args)}")
        return self.kernel(items, *values)

    def warm(self, dummy):
        """One launch that does nothing (every scalar 0: each kernel then returns at its bounds
        check) with this kernel's work-group size, so that the driver compiles its work-group
        function now: PoCL compiles one per kernel and local size at the first launch (up to
        1.4 s each with an empty kernel cache), which would otherwise fall into the first
        add(). ``dummy``: a small zeroed buffer for every buffer argument."""
        cl = self.kernel.h.cl
        values = [cl.LocalMemory(4 * max(1, self.local or 1)) if local else
                  (dummy if letter == "b" else 0) for _, letter, local in self.sig]
        self.kernel((1,), *values)


class Buffers:
    """The device buffers of one object, released together."""

    def __init__(self, handle):
        self.h = handle
        self.all = []

    def keep(self, buf):
        self.all.append(buf)
        return buf

    def zeros(self, nfloats, host=False, dtype=np.float32):
        """A zero-filled buffer of nfloats values (host-visible memory on CPU devices, or
        where ``host``)."""
        h, cl = self.h, self.h.cl
        nbytes = int(nfloats) * np.dtype(dtype).itemsize
        if host or h.unified:
            b = _alloc(h, -(-nbytes // 4))
        else:
            b = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, nbytes)
        cl.enqueue_fill_buffer(h.queue, b, np.float32(0), 0, 4 * (-(-nbytes // 4)))
        return self.keep(b)

    def upload(self, host, dtype=np.float32):
        """A read-only buffer holding a copy of the host array."""
        cl = self.h.cl
        return self.keep(cl.Buffer(self.h.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                                   hostbuf=np.ascontiguousarray(host, dtype=dtype)))

    def filled(self, shape, fill, dtype=np.float32):
        """A read-only buffer of ``shape`` written in place: ``fill(view)`` gets the buffer
        mapped for writing (its own memory on CPU devices) and must set every value; no host
        copy of the contents is made (a device-layout panel of X_db: 109 MB at 100k x 256)."""
        h, cl = self.h, self.h.cl
        nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
        b = self.keep(cl.Buffer(h.context, cl.mem_flags.READ_ONLY | (
            cl.mem_flags.ALLOC_HOST_PTR if h.unified else 0), max(nbytes, 4)))
        view, _ = cl.enqueue_map_buffer(h.queue, b, cl.map_flags.WRITE_INVALIDATE_REGION, 0,
                                        tuple(shape), dtype)
        try:
            fill(view)
        finally:
            view.base.release(h.queue)
        return b

    def release(self):
        for b in self.all:
            try:
                b.release()
            except Exception:
                pass
        self.all = []
