"""`min`'s sort of a low-rank side's long segments in chunks (prcl.icm.candidates.split.sort_call,
kernels/candidates_split.cl: per-chunk insertion sorts, then merge passes of one work-item per
chunk): order[] and tstart[] equal a numpy model of the insertion sort it replaces (a stable
sort by p, descending, of the previous order: np.argsort(-p[order_prev], kind="stable")), as the
serial kernel's (SERIAL_SORT) do, on segments with many ties (-0.0 beside 0.0 among them), ties
across chunk and run boundaries, one tie group over a whole segment, prime lengths and chunk
sizes, and a segment as long as every list; a whole `min` run gives the same bits either way."""
import numpy as np
import pytest

from prcl.icm.candidates import split
from prcl.params import Params

from test_candidates_split import heavy_tailed, run

DEFINES = {"PRCL_DV": 1, "PRCL_CAND_EXCL": 1, "PRCL_CAND_MUL": 0, "PRCL_CAND_LOOP": 0,
           "PRCL_CAND_FIRST": 1}


def model(segptr, long_, nodes, p, prev, ch):
    """(order, tstart) of the stable descending sort of each long segment's previous order."""
    order, tstart = prev.copy(), []
    for g in long_:
        a0, a1 = segptr[g], segptr[g + 1]
        seg = prev[a0:a1]
        seg = seg[np.argsort(-p[nodes[seg]], kind="stable")]
        order[a0:a1] = seg
        ps = p[nodes[seg]]
        starts = np.flatnonzero(np.r_[True, ps[1:] != ps[:-1]])
        for c0 in range(0, a1 - a0, ch):
            tstart.append(a0 + starts[np.searchsorted(starts, c0, side="right") - 1])
    return order, np.array(tstart, dtype=np.int64)


def device_sort(h, segptr, long_, members, p, prev, ch, serial, monkeypatch):
    cl = h.cl
    sizes = np.diff(segptr)[long_]
    nch = -(-sizes // ch)
    cbase, cseg = split.chunk_index(nch)
    rw = cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR

    def buf(a, dtype):
        a = np.ascontiguousarray(a, dtype=dtype)
        return cl.Buffer(h.context, rw, hostbuf=a if a.size else np.zeros(1, dtype))
    order = buf(prev, np.int32)
    tstart = buf(np.full(int(cbase[-1]), -7), np.int32)
    index = tuple(buf(a, np.int32) for a in (long_, cbase, cseg))
    d = {**DEFINES, "PRCL_CAND_IDENTITY": int(members is None), "PRCL_CH": ch}
    pb = buf(p, np.float32)
    mb = buf(np.zeros(1) if members is None else members, np.int32)
    monkeypatch.setattr(split, "SERIAL_SORT", serial)
    keep = []
    call = split.sort_call(h, d, nch, index, buf(segptr, np.int32), mb, lambda: pb, order,
                           tstart, keep)
    call()
    out_o, out_t = np.empty(prev.size, np.int32), np.empty(int(cbase[-1]), np.int32)
    cl.enqueue_copy(h.queue, out_o, order)
    cl.enqueue_copy(h.queue, out_t, tstart)
    h.queue.finish()
    return out_o, out_t


def case(seed, sizes, long_, values, identity):
    """segptr, members (or None), p, and a previous order (each segment's positions shuffled)."""
    rng = np.random.default_rng(seed)
    segptr = np.r_[0, np.cumsum(sizes)].astype(np.int64)
    count = int(segptr[-1])
    members = None if identity else rng.permutation(count)
    nodes = np.arange(count) if identity else members
    p = np.asarray(values(rng, count), dtype=np.float32)
    prev = np.concatenate([a0 + rng.permutation(a1 - a0) for a0, a1 in zip(segptr[:-1], segptr[1:])])
    return segptr, np.asarray(long_), members, nodes, p, prev


def few(rng, n):
    """Four values, 0.0 and -0.0 among them: tie groups everywhere."""
    return rng.choice(np.array([0.5, 0.0, -0.0, -1.25], dtype=np.float32), n)


CASES = {
    # sizes (primes, one long segment of the length of every list), the long ones, p's values
    "many ties": ([101, 7, 257, 3, 31, 2, 503], [0, 2, 4, 6], few),
    "one tie group": ([97, 11, 131], [0, 2], lambda rng, n: np.full(n, 0.25)),
    "distinct": ([211, 5, 67], [0, 2], lambda rng, n: rng.standard_normal(n)),
    "reversed": ([127, 61], [0, 1], lambda rng, n: np.arange(n, dtype=np.float64)),
    "groups of 3": ([199, 89], [0, 1],
                    lambda rng, n: np.repeat(rng.standard_normal(-(-n // 3)), 3)[:n]),
}


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("ch", [2, 3, 5, 7, 64])
@pytest.mark.parametrize("identity", [True, False])
def test_the_sort_is_the_stable_sort_of_the_previous_order(cl_handle, monkeypatch, name, ch,
                                                           identity):
    sizes, long_, values = CASES[name]
    segptr, long_, members, nodes, p, prev = case(len(name) + ch, sizes, long_, values, identity)
    want_o, want_t = model(segptr, long_, nodes, p, prev, ch)
    nch = -(-np.diff(segptr)[long_] // ch)
    assert name != "many ties" or (nch.max() > 2 and split.merge_passes(nch) >= 2)
    for serial in (False, True):
        got_o, got_t = device_sort(cl_handle, segptr, long_, members, p, prev, ch, serial,
                                   monkeypatch)
        assert np.array_equal(got_o, want_o), (serial, np.flatnonzero(got_o != want_o)[:10])
        assert np.array_equal(got_t, want_t), (serial, got_t[:20], want_t[:20])


def test_the_model_keeps_ties_in_their_previous_order():
    """The model itself: equal p keep the previous relative order, -0.0 ties with 0.0."""
    p = np.array([0.0, 1.0, -0.0, 1.0, 0.5], dtype=np.float32)
    prev = np.array([3, 2, 4, 0, 1])
    order, tstart = model(np.array([0, 5]), [0], np.arange(5), p, prev, 2)
    assert order.tolist() == [3, 1, 4, 2, 0] and tstart.tolist() == [0, 2, 3]


@pytest.mark.parametrize("nch,passes", [([1], 0), ([2], 2), ([3, 1], 2), ([4], 2), ([5], 4),
                                        ([1024, 7], 10), ([1025], 12)])
def test_merge_passes(nch, passes):
    assert split.merge_passes(np.array(nch)) == passes


def test_a_min_run_gives_the_same_bits_with_either_sort(cl_handle, monkeypatch):
    """401 x 503, one row in every list and 20 rows in 30 % of them, seq on, 4 iterations."""
    Xd, Xq, lists = heavy_tailed(401, 503, 20, seed=7)
    params = Params(method="min", max_iter=4, tol=0)
    monkeypatch.setattr(split, "SERIAL_SORT", True)
    prob, old = run(cl_handle, Xd, Xq, lists, params)
    monkeypatch.setattr(split, "SERIAL_SORT", False)
    _, new = run(cl_handle, Xd, Xq, lists, params)
    assert np.sum(prob.q.sizes > split.SPLIT_MIN) >= 20 and old.iterations == new.iterations
    assert np.array_equal(old.values, new.values)
