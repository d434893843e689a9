"""The launch of one low-rank side's sums with its long segments in chunks (hub rows): the
segments of at most SPLIT_MIN members run one work-item each (prcl_cand_lowrank), the longer
ones are cut into chunks of at most chunk_size() members, summed per chunk, reduced over each
segment's chunks and applied per chunk (kernels/candidates_split.cl), so that no work-item's
descriptor reads grow with a row's list length beyond a chunk (or a segment's count of chunks);
`min`'s sort of a long segment by p (stable, from the last iteration's order) is split too: each
chunk sorted by one work-item, then merge passes of one work-item per chunk (sort_call).
"""
from __future__ import annotations

import numpy as np

from .defines import KERNEL_FILE

SPLIT_KERNEL_FILE = "candidates_split.cl"
#: Segments longer than this run in chunks.
SPLIT_MIN = 64
#: Members per chunk (at least; grown so that a segment has at most MAX_CHUNKS chunks).
CHUNK = 64
MAX_CHUNKS = 1024
#: `min`'s long segments sorted by one work-item each (prcl_split_sort, the insertion sort of
#: the whole segment before the split sort): only for benchmarks/bench_hubs.py's comparison.
SERIAL_SORT = False


def chunk_size(longest: int) -> int:
    """Members per chunk for a side whose longest segment has `longest` members."""
    return max(CHUNK, -(-int(longest) // MAX_CHUNKS))


def _long_chunks(side):
    """(long segments, chunk size, chunks per long segment) of a side."""
    sizes = side.sizes
    long_ = np.flatnonzero(sizes > SPLIT_MIN)
    ch = chunk_size(sizes[long_].max()) if long_.size else CHUNK
    return long_, ch, -(-sizes[long_] // ch)


def split_bytes(side) -> int:
    """Device bytes of a side's chunk buffers (partial sums, tie starts, indices; `min`'s sort
    scratch is counted for every method)."""
    long_, ch, nch = _long_chunks(side)
    nchunk = int(nch.sum())
    return (nchunk * (32 * (3 * side.dv + 1) + 12 + 4 * ch) + 8 * long_.size
            + 4 * side.sizes.size)


def chunk_index(nch):
    """(cbase, cseg) of long segments with nch chunks each: the first chunk of each segment
    (and the total at the end), and each chunk's long segment."""
    nch = np.asarray(nch, dtype=np.int64)
    cbase = np.zeros(nch.size + 1, dtype=np.int64)
    np.cumsum(nch, out=cbase[1:])
    return cbase, np.repeat(np.arange(nch.size), nch)


def merge_passes(nch) -> int:
    """The merge passes of the split sort: enough to merge a segment's `nch` sorted chunks into
    one run (ceil(log2(max nch))), made even so that the ping-pong ends in order[]."""
    top = int(np.max(nch)) if np.size(nch) else 1
    k = max(0, top - 1).bit_length()
    return k + (k & 1)


def sort_call(h, defines, nch, index, segptr, members, get_p, order, tstart, keep):
    """The launch of `min`'s sort of the long segments (kernels/candidates_split.cl): order[]
    sorted by p (descending, stable from its present order) and tstart[] (the start of the tie
    group holding each chunk's first position). nch: the chunks of each long segment; index:
    the (lseg, cbase, cseg) buffers; get_p: returns the iterate's buffer at the call (the
    stepper swaps it); defines hold PRCL_CH; the scratch buffers go to `keep`."""
    cl = h.cl
    lseg, cbase, cseg = index
    nlong, nchunk, ch = int(np.size(nch)), int(np.sum(nch)), int(defines["PRCL_CH"])
    if SERIAL_SORT:
        k = h.launcher(SPLIT_KERNEL_FILE, "prcl_split_sort", defines, "ibbbbbbb")
        return lambda: k((nlong,), nlong, lseg, cbase, segptr, members, get_p(), order, tstart)
    scratch = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * max(1, nchunk * ch))
    tl = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * max(1, nchunk))
    keep += [scratch, tl]
    k_chunks = h.launcher(SPLIT_KERNEL_FILE, "prcl_sort_chunks", defines, "ibbbbbbb")
    k_merge = h.launcher(SPLIT_KERNEL_FILE, "prcl_sort_merge", defines, "ibbbbbbiibb")
    k_tlast = h.launcher(SPLIT_KERNEL_FILE, "prcl_sort_tlast", defines, "ibbbbbbbb")
    k_tstart = h.launcher(SPLIT_KERNEL_FILE, "prcl_sort_tstart", defines, "ibbbbbbbb")
    passes = merge_passes(nch)

    def call():
        p = get_p()
        idx = (cseg, lseg, cbase, segptr, members, p)
        k_chunks((nchunk,), nchunk, *idx, order)
        src, dst = order, scratch
        for k in range(passes):
            k_merge((nchunk,), nchunk, *idx, np.int32(ch << k), np.int32(src is order), src, dst)
            src, dst = dst, src
        k_tlast((nchunk,), nchunk, *idx, order, tl)
        k_tstart((nlong,), nlong, lseg, cbase, segptr, members, p, order, tl, tstart)
    return call


def initial_order(side, shat) -> np.ndarray:
    """Each segment's positions sorted by s_hat (the first iterate), descending: the `min`
    scans' order[] to start from (the kernels' insertion sorts then only repair it)."""
    count = int(side.segptr[-1])
    pos = np.arange(count)
    nodes = pos if side.members is None else np.asarray(side.members, dtype=np.int64)
    seg = np.repeat(np.arange(side.segptr.size - 1), side.sizes)
    return np.lexsort((pos, -np.asarray(shat, dtype=np.float64)[nodes], seg))


def lowrank_call(st, side, defines, upload, segptr, members, order, group):
    """The per-step launch of a low-rank side (st: the CandidateStepper, its P / y / y2 and sums;
    segptr, members, order: the side's buffers; group: the work-group size of prcl_cand_lowrank)."""
    h, cl = st.h, st.h.cl
    long_, ch, nch = _long_chunks(side)
    short = np.flatnonzero(side.sizes <= SPLIT_MIN)
    uidx = upload(side.uidx, np.int32)
    X = upload(side.X, np.float32)
    gself = upload(side.gself, np.float32)
    consts = (np.float32(side.lo), np.float32(1.0 / side.s), np.float32(side.c_loop),
              np.float32(side.c_excl))
    calls = []
    if short.size:
        segs = upload(short, np.int32)
        k = h.launcher(KERNEL_FILE, "prcl_cand_lowrank", defines, "ibbbbbbbbbffffbbb", want=group)
        calls.append(lambda: k((short.size,), short.size, segs, segptr, members, uidx, X, gself,
                               st.P, st.y, st.y2, *consts, order, st.acc_num, st.acc_den))
    if long_.size:
        cbase, cseg = chunk_index(nch)
        nchunk = int(cbase[-1])
        d = {**defines, "PRCL_CH": ch}
        lseg_b, cbase_b, cseg_b = (upload(a, np.int32) for a in (long_, cbase, cseg))
        nc = 3 * side.dv + 1
        part = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 32 * nc * nchunk)
        tstart = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4 * nchunk)
        st._bufs += [part, tstart]
        k_chunk = h.launcher(SPLIT_KERNEL_FILE, "prcl_split_chunk", d, "ibbbbbbbbbbbb")
        k_scan = h.launcher(SPLIT_KERNEL_FILE, "prcl_split_scan", d, "ibb")
        k_apply = h.launcher(SPLIT_KERNEL_FILE, "prcl_split_apply", d, "ibbbbbbbbbbbffffbbbbb")
        minx = defines["PRCL_CAND_EXCL"] and not defines["PRCL_CAND_MUL"]
        sort = sort_call(h, d, nch, (lseg_b, cbase_b, cseg_b), segptr, members,
                         lambda: st.P, order, tstart, st._bufs) if minx else None
        nl = int(long_.size)

        def split():
            if sort is not None:
                sort()
            k_chunk((nchunk,), nchunk, cseg_b, lseg_b, cbase_b, segptr, members, uidx, X, st.P,
                    st.y, st.y2, order, part)
            k_scan((nl * nc,), nl, cbase_b, part)
            k_apply((nchunk,), nchunk, cseg_b, lseg_b, cbase_b, segptr, members, uidx, X, gself,
                    st.P, st.y, st.y2, *consts, order, tstart, part, st.acc_num, st.acc_den)
        calls.append(split)

    def call():
        for c in calls:
            c()
    return call
