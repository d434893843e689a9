"""Device buffers and memory checks of the base layer: every engine allocates, uploads, maps
and sizes its matrices through these helpers (float32, SLACK_FLOATS zeroed floats after each
matrix), and fails up front, naming the bytes, when a run cannot fit."""
from __future__ import annotations

import numpy as np

from .errors import DeviceMemoryError
from .validate import fill_normalized


#: Every matrix buffer gets this many zeroed floats past its end: the last column block of
#: a kernel may load a full vector across a row end (never storing those lanes).
SLACK_FLOATS = 16
PAGE = 4096                     # host_buffer's alignment (PoCL wants 128 bytes or less)
#: host_buffer's switch (benchmarks/bench_host_buffers.py compares both in one process)
HOST_BUFFERS = True


def check_alloc(handle, nbytes: int, what: str = "a buffer"):
    """DeviceMemoryError where one buffer of nbytes exceeds the device's (possibly emulated,
    prcl.limits) largest allocation."""
    limit = handle.limits.max_alloc
    if nbytes > limit:
        raise DeviceMemoryError(f"{what} of {nbytes / 2**20:.1f} MiB exceeds the largest buffer "
                                f"{handle.device.name} allows ({limit / 2**20:.1f} MiB"
                                f"{', emulated' if 'alloc' in handle.limits.emulated else ''})")


def _alloc(handle, nfloats, read_only=False):
    cl = handle.cl
    check_alloc(handle, 4 * nfloats)
    flags = cl.mem_flags.READ_ONLY if read_only else cl.mem_flags.READ_WRITE
    if handle.unified:
        flags |= cl.mem_flags.ALLOC_HOST_PTR        # host memory: maps are zero-copy
    return cl.Buffer(handle.context, flags, 4 * nfloats)


def map_matrix(handle, buf, M, N, write=True, read=True):
    """Map the M x N head of a matrix buffer (blocking); release with ``arr.base.release()``."""
    cl = handle.cl
    flags = 0
    if read:
        flags |= cl.map_flags.READ
    if write:
        flags |= cl.map_flags.WRITE if read else cl.map_flags.WRITE_INVALIDATE_REGION
    arr, _ = cl.enqueue_map_buffer(handle.queue, buf, flags, 0, (M, N), np.float32)
    return arr


def unmap_matrix(handle, arr):
    """Release a map made by map_matrix."""
    arr.base.release(handle.queue)


def _fill(dst, A, lo, scale, transpose=False):
    """fill_normalized in row blocks of ~2 MB of float64 (its temporaries would otherwise stay
    in the heap, counted in the peak RSS, for the rest of the run)."""
    rows = max(1, (1 << 18) // max(dst.shape[1], 1))
    for r0 in range(0, dst.shape[0], rows):
        r1 = min(dst.shape[0], r0 + rows)
        fill_normalized(dst[r0:r1], A[:, r0:r1] if transpose else A[r0:r1], lo, scale, transpose)


def device_matrix(handle, A: np.ndarray, read_only=True, lo=0.0, scale=None):
    """Upload a matrix as float32, (A - lo) * scale if scale is given, with SLACK_FLOATS zeroed
    floats after it. On CPU devices the buffer is mapped and filled in row blocks: the device
    buffer is the only float32 copy (a memory-mapped input is read block by block)."""
    cl = handle.cl
    M, N = A.shape
    if handle.unified:
        buf = _alloc(handle, M * N + SLACK_FLOATS, read_only=False)
        flat, _ = cl.enqueue_map_buffer(handle.queue, buf, cl.map_flags.WRITE_INVALIDATE_REGION,
                                        0, (M * N + SLACK_FLOATS,), np.float32)
        _fill(flat[:M * N].reshape(M, N), A, lo, scale)
        flat[M * N:] = 0.0
        flat.base.release(handle.queue)
        return buf
    check_alloc(handle, 4 * (M * N + SLACK_FLOATS), f"a {M} x {N} matrix")
    A32 = np.empty((M, N), dtype=np.float32)
    fill_normalized(A32, A, lo, scale)
    buf = cl.Buffer(handle.context, cl.mem_flags.READ_ONLY if read_only else cl.mem_flags.READ_WRITE,
                    4 * (M * N + SLACK_FLOATS))
    cl.enqueue_copy(handle.queue, buf, A32)
    cl.enqueue_fill_buffer(handle.queue, buf, np.float32(0), 4 * M * N, 4 * SLACK_FLOATS)
    return buf


def borrowable(handle, A) -> bool:
    """Whether A can back a device buffer as it is: a CPU device (host memory, zero-copy
    USE_HOST_PTR) and a C-contiguous, aligned float32 array."""
    return (handle.unified and isinstance(A, np.ndarray) and A.dtype == np.float32
            and A.ndim == 2 and A.flags.c_contiguous and A.flags.aligned and A.size > 0)


def borrow_matrix(handle, A):
    """A read-only device buffer on the caller's float32 array itself (CPU devices: PoCL uses
    the host memory, no copy), or None where the driver refuses it. Kernels must not read
    past its end (no slack): only the prior term of the reducer and the reset read it."""
    cl = handle.cl
    try:
        return cl.Buffer(handle.context, cl.mem_flags.READ_ONLY | cl.mem_flags.USE_HOST_PTR,
                         hostbuf=A)
    except (cl.Error, TypeError, ValueError):
        return None


def _aligned(n, dtype):
    """n uninitialised elements of dtype at a page boundary."""
    nbytes = n * np.dtype(dtype).itemsize
    raw = np.empty(nbytes + PAGE, dtype=np.uint8)
    off = (-raw.ctypes.data) % PAGE
    return raw[off:off + nbytes].view(dtype)


def host_buffer(handle, a=None, nfloats=0, writable=False):
    """On a unified (CPU) device, a buffer on a page-aligned host array (USE_HOST_PTR): the
    array ``a`` itself where the buffer is read-only and ``a`` page-aligned and C-contiguous,
    else an aligned copy of it (or ``nfloats`` uninitialised float32 where ``a`` is None).
    numpy asks the kernel for transparent huge pages on such arrays, while PoCL's own buffers
    get 4 KiB pages: the candidate kernels' random row gathers run ~1.6x faster from them.
    Returns (buffer, host array to keep alive while the buffer lives; nobody may write it),
    or None on a discrete device or where the driver refuses it."""
    if not (handle.unified and HOST_BUFFERS):
        return None
    cl = handle.cl
    if a is None:
        a = _aligned(max(1, nfloats), np.float32)
    elif a.size == 0 or writable or not (a.flags.c_contiguous and a.flags.writeable
                                         and a.ctypes.data % PAGE == 0):
        b = _aligned(max(1, a.size), a.dtype)
        b[:] = a.ravel() if a.size else 0
        a = b
    flags = (cl.mem_flags.READ_WRITE if writable else cl.mem_flags.READ_ONLY) | cl.mem_flags.USE_HOST_PTR
    try:
        return cl.Buffer(handle.context, flags, hostbuf=a), a
    except (cl.Error, TypeError, ValueError):
        return None


def empty_matrix(handle, M: int, N: int):
    """A zero-filled M x N float32 device matrix with slack (host memory on CPU devices)."""
    cl = handle.cl
    nbytes = 4 * (M * N + SLACK_FLOATS)
    buf = _alloc(handle, M * N + SLACK_FLOATS)
    cl.enqueue_fill_buffer(handle.queue, buf, np.float32(0), 0, nbytes)
    return buf


def available_host_memory():
    """Bytes of host memory available now (MemAvailable), or None where it cannot be read."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def check_memory(handle, M, N, reducer_bytes, largest_side=0, host_available=None, host_extra=0):
    """Fail up front, naming the bytes, when a run cannot fit the device (or, for CPU devices,
    whose buffers live in host memory, the host). Returns the device bytes needed."""
    dev, lim = handle.device, handle.limits
    gib = 2.0 ** 30
    # the dense stepper's buffers: S_hat, P, S (+ den with intra-set sums), prcl.icm.update
    total = 4 * (M * N + SLACK_FLOATS) * (3 + bool(reducer_bytes > 0)) + reducer_bytes
    biggest = 4 * (max(M * N, largest_side) + SLACK_FLOATS)
    if biggest > lim.max_alloc:
        raise DeviceMemoryError(
            f"a {M} x {N} run needs single buffers of {biggest / gib:.2f} GiB but {dev.name} "
            f"allows at most {lim.max_alloc / gib:.2f} GiB per buffer")
    if total > lim.global_mem:
        raise DeviceMemoryError(
            f"a {M} x {N} run needs {total / gib:.2f} GiB of device memory but {dev.name} has "
            f"{lim.global_mem / gib:.2f} GiB")
    # host side: the float32 conversions made while uploading (+ the buffers on a CPU device)
    host = 4 * M * N + biggest + host_extra + (total if handle.unified else 0)
    avail = available_host_memory() if host_available is None else host_available
    if avail is not None and host > avail:
        raise DeviceMemoryError(
            f"a {M} x {N} run needs {host / gib:.2f} GiB of host memory "
            f"({'device buffers in host memory on ' + dev.name + ' plus ' if handle.unified else ''}"
            f"upload conversions) but only {avail / gib:.2f} GiB is available")
    return total
