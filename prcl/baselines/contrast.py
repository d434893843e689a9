"""SeqSLAM's local contrast enhancement on the device (kernels/baselines.cl) and the device
steps the baselines share (min / max, affine maps, SeqConv's lines through an affine map).
:func:`enhance_buffer` is also ICM's ``enhance=`` input (SPEC 7)."""
from __future__ import annotations

import numpy as np

from ..device import get_handle
from ..errors import InputError
from ..memory import SLACK_FLOATS, _alloc, check_memory, device_matrix
from ..params import SEQSLAM_R, SLOPES_TENTHS
from ..seqlines import openseqslam_defines, seq_defines

KERNEL_FILE = "contrast.cl"


#: Consecutive columns per work-item on CPU devices (one float vector; 1 on GPUs).
CPU_VEC = 8


#: Work-items of the min / max reduction (each scans a strided share; the host combines).
MINMAX_ITEMS = 4096


def _handle(device):
    return get_handle(device)


def _vec(h) -> int:
    return CPU_VEC if h.is_cpu else 1


def _kernel(h, name, args, file=KERNEL_FILE, want=64):
    """The typed launcher of a kernel of contrast.cl / delta.cl (the vector width _vec(h) is
    the only build option)."""
    return h.launcher(file, name, {"PRCL_VEC": _vec(h)}, args, want)


def new_matrix(h, M: int, N: int):
    """An M x N float32 device matrix whose contents the caller overwrites (only the slack
    after it is zeroed, see prcl.reduce.SLACK_FLOATS)."""
    buf = _alloc(h, M * N + SLACK_FLOATS)
    h.cl.enqueue_fill_buffer(h.queue, buf, np.float32(0), 4 * M * N, 4 * SLACK_FLOATS)
    return buf


def zscore(h, X, M: int, N: int, R: int = SEQSLAM_R):
    """Z = -DD before its global shift (kernels/baselines.cl prcl_zscore) of the M x N device
    matrix X (norm(S) or S) into a new device matrix; the caller releases it."""
    kern = _kernel(h, "prcl_zscore", "iiibb")
    Z = new_matrix(h, M, N)
    try:
        kern((-(-N // _vec(h)), M), M, N, R // 2, X, Z)
    except BaseException:
        Z.release()
        raise
    return Z


def minmax(h, X, n: int):
    """(min, max) of the first n floats of the device buffer X (a device reduction to
    MINMAX_ITEMS partial pairs, combined on the host)."""
    cl = h.cl
    if _vec(h) > 1:     # CPUs: contiguous chunks, a few per compute unit
        kern = _kernel(h, "prcl_minmax", "llbb", want=1)
        G = min(8 * int(h.device.max_compute_units), max(1, n // 4096))
    else:               # GPUs: strided over many work-items
        kern = _kernel(h, "prcl_minmax", "llbb")
        G = kern.grid((MINMAX_ITEMS,))[0][0]
    chunk = -(-n // G)
    part = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 8 * G)
    try:
        kern((G,), n, chunk, X, part)
        host = np.empty(2 * G, dtype=np.float32)
        cl.enqueue_copy(h.queue, host, part)
    finally:
        part.release()
    return float(host[0::2].min()), float(host[1::2].max())


def affine(h, X, n: int, lo: float, scale: float):
    """X = (X - lo) * scale in place on the device (the first n floats)."""
    kern = _kernel(h, "prcl_affine", "lffb")
    kern((-(-n // _vec(h)),), n, lo, scale, X)


def seq_affine(h, P, out, M: int, N: int, L: int, causal: bool, slopes=SLOPES_TENTHS,
               lo: float = 0.0, scale: float = 1.0):
    """out = (SeqConv(P) - lo) * scale: SeqConv's line mean (kernels/seqconv.cl) over the given
    slopes, max over slopes, through an affine map."""
    width = _vec(h)
    defines = seq_defines(L, True, causal, slopes)
    if width > 1:
        defines["PRCL_SEQ_VEC"] = width
    kern = h.launcher(KERNEL_FILE, "prcl_seq_affine", defines, "iibffb")
    kern((-(-N // width), M), M, N, P, lo, scale, out)


def openseq(h, Z, out, M: int, N: int, L: int, zmax: float):
    """out = OpenSeqSLAM's per-cell trajectory scores (kernels/contrast.cl prcl_openseq) of
    DD = zmax - Z, +inf where the original reports none."""
    defines = {"PRCL_VEC": _vec(h), **openseqslam_defines(L)}
    kern = h.launcher(KERNEL_FILE, "prcl_openseq", defines, "iibfb")
    kern((-(-N // _vec(h)), M), M, N, Z, zmax, out)


def upload_normalized(h, S, lo: float, scale: float):
    """norm(S) = (S - lo) * scale as a new device matrix. A float32 S is copied as it is and
    normalised on the device (the copy is the cheap part of an upload); any other dtype is
    normalised on the host in float64 on the way, before its float32 rounding (which would
    otherwise lose what distinguishes nearby values far from 0)."""
    if S.dtype != np.float32:
        return device_matrix(h, S, read_only=False, lo=lo, scale=scale)
    X = device_matrix(h, S, read_only=False)
    try:
        affine(h, X, S.shape[0] * S.shape[1], lo, scale)
    except BaseException:
        X.release()
        raise
    return X


def read_matrix(h, buf, M: int, N: int) -> np.ndarray:
    out = np.empty((M, N), dtype=np.float32)
    h.cl.enqueue_copy(h.queue, out, buf)
    return out


def enhance_buffer(h, X, M: int, N: int, enhance: str, L: int = 11, causal: bool = False,
                   R: int = SEQSLAM_R):
    """ICM's S_hat with enhance= (SPEC 7), computed in device memory from the M x N device
    matrix X (norm(S), or S: both give the same result): "contrast" norm(-DD), "seqslam"
    norm(seqslam(S)) (SeqConv's lines with the run's L and causal). Takes X over (it is only
    read, then released, so it may be a read-only buffer) and returns a new buffer holding
    S_hat; on failure everything is released. InputError if the result is constant."""
    bufs = [X]
    try:
        if enhance not in ("contrast", "seqslam"):
            raise InputError(f"enhance must be 'contrast' or 'seqslam', got {enhance!r}")
        Z = zscore(h, X, M, N, R)
        bufs.append(Z)
        bufs.remove(X)
        X.release()
        if enhance == "contrast":          # -DD = Z - max Z: norm(-DD) = norm(Z)
            out, what = Z, "S after contrast enhancement (-DD)"
        else:                              # SeqConv(Z) = seqslam(S) + max Z
            out, what = new_matrix(h, M, N), "seqslam(S)"
            bufs.append(out)
            seq_affine(h, Z, out, M, N, L, causal)
            bufs.remove(Z)
            Z.release()
        lo, hi = minmax(h, out, M * N)
        if not hi > lo:
            raise InputError(f"{what} is constant (every value is {lo:g}): it cannot be min-max "
                             "normalised (every contrast window along the database axis is "
                             f"constant{': S has one row' if M == 1 else ''})")
        affine(h, out, M * N, lo, 1.0 / (hi - lo))
        return out
    except BaseException:
        for b in bufs:
            b.release()
        raise


def _check_memory(h, M, N):
    check_memory(h, M, N, 0)


def device_input(S, device, lo: float, scale: float):
    """(handle, norm(S) as a new device matrix) for a baseline on S: the device resolved, the
    memory checked, S uploaded (upload_normalized)."""
    h = _handle(device)
    _check_memory(h, *S.shape)
    return h, upload_normalized(h, S, lo, scale)
