"""Hub rows in chunks (prcl/icm/candidates/split.py, kernels/candidates_split.cl): a low-rank
side's long segments summed per chunk, reduced per segment and applied per chunk give the
float64 reference's result (prcl/reference/candidates.py) as the one-work-item-per-segment
kernel does, for a row in every query's list, a heavy-tailed distribution of list lengths, ties
of p across chunk boundaries (`min`), and awkward sizes and chunk sizes."""
import numpy as np
import pytest

import prcl
from prcl.icm import candidates as cand
from prcl.icm.candidates import split
from prcl.params import Params
from prcl.reference.candidates import resolve_candidates

from test_candidates import compare, unit


def lists_with_hubs(rng, M, N, K, hubs):
    """K distinct rows per query: each hub (row, fraction) listed by that fraction of the queries
    (the first hubs first, at most K), the rest drawn from the other rows."""
    pool = np.setdiff1d(np.arange(M), [row for row, _ in hubs])
    lists = np.empty((N, K), dtype=np.int64)
    for j in range(N):
        mine = [row for row, frac in hubs if rng.random() < frac][:K]
        lists[j] = mine + list(rng.choice(pool, size=K - len(mine), replace=False))
    return lists


def run(handle, Xd, Xq, lists, params, db=True):
    kind, value = resolve_candidates(lists, Xd.shape[0], Xq.shape[0])
    prob = cand.build_descriptors(handle, unit(Xd), unit(Xq), kind, value, params,
                                  sides="lowrank")
    assert prob.q.kind == "lowrank" and (prob.db is not None) == db
    return prob, cand.run_problem(handle, prob, params)


def check(handle, monkeypatch, Xd, Xq, lists, method, split_min, chunk, db=True, **kw):
    w = {} if db else dict(w_loop_db=0.0, w_excl_db=0.0)
    params = Params(method=method, max_iter=3, tol=0, **w, **kw)
    monkeypatch.setattr(split, "SPLIT_MIN", 1 << 30)
    _, whole = run(handle, Xd, Xq, lists, params, db)
    monkeypatch.setattr(split, "SPLIT_MIN", split_min)
    monkeypatch.setattr(split, "CHUNK", chunk)
    prob, dev = run(handle, Xd, Xq, lists, params, db)
    longest = int(prob.q.sizes.max())
    assert longest > split_min, "the case has a segment in chunks"
    ref = prcl.optimize_descriptors(Xd, Xq, params, backend="numpy", candidates=lists)
    compare(dev, ref, method)
    compare(whole, ref, method)
    err = np.abs(dev.values.astype(np.float64) - whole.values)
    if method == "mul":
        assert err.max() < 2e-4
    else:
        assert np.mean(err > 2e-4) <= 2e-3
    return longest


@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("db", [True, False])
@pytest.mark.parametrize("M,N,d,K,chunk", [(41, 67, 13, 4, 5), (29, 101, 7, 3, 7),
                                           (53, 37, 17, 5, 3)])
def test_a_row_in_every_list(cl_handle, monkeypatch, M, N, d, K, chunk, method, db):
    rng = np.random.default_rng(M + N + K)
    Xd, Xq = rng.standard_normal((M, d)), rng.standard_normal((N, d))
    lists = lists_with_hubs(rng, M, N, K, [(0, 1.0)])
    assert np.all(np.any(lists == 0, axis=1))
    longest = check(cl_handle, monkeypatch, Xd, Xq, lists, method, split_min=chunk - 1,
                    chunk=chunk, db=db)
    assert longest == N


@pytest.mark.parametrize("method", ["mul", "min"])
def test_ties_across_chunks(cl_handle, monkeypatch, method):
    """Queries repeated (equal p along the hub row at the start): `min`'s tie groups cross chunk
    boundaries and a group that began in an earlier chunk is scored with what was before it."""
    rng = np.random.default_rng(11)
    M, d = 31, 9
    base = rng.standard_normal((23, d))
    Xq = np.repeat(base, 3, axis=0)[:67]          # groups of 3 equal queries, chunk 2: crossing
    Xd = rng.standard_normal((M, d))
    lists = lists_with_hubs(rng, M, Xq.shape[0], 3, [(0, 1.0), (1, 0.6)])
    lists = np.repeat(lists[::3], 3, axis=0)[:67]  # the equal queries list the same rows
    check(cl_handle, monkeypatch, Xd, Xq, lists, method, split_min=2, chunk=2, seq=False)


def heavy_tailed(M, N, hubs, seed):
    """One row in every list and `hubs` rows in 30 % of them (the measured 10^6 shape)."""
    rng = np.random.default_rng(seed)
    d, K = 16, 25
    Xd, Xq = rng.standard_normal((M, d)), rng.standard_normal((N, d))
    rows = rng.choice(np.arange(1, M), hubs, replace=False)
    lists = lists_with_hubs(rng, M, N, K, [(0, 1.0)] + [(int(r), 0.3) for r in rows])
    return Xd, Xq, lists


@pytest.mark.parametrize("method", ["mul", "min"])
def test_heavy_tailed_lists_at_the_default_chunks(cl_handle, method):
    """401 x 503, one row in every list and 20 rows in 30 % of them, the module's own
    SPLIT_MIN and CHUNK, against the reference."""
    Xd, Xq, lists = heavy_tailed(401, 503, 20, seed=5)
    params = Params(method=method, max_iter=3, tol=0)
    prob, dev = run(cl_handle, Xd, Xq, lists, params)
    sizes = prob.q.sizes
    assert sizes.max() == 503 and np.sum(sizes > split.SPLIT_MIN) >= 20
    ref = prcl.optimize_descriptors(Xd, Xq, params, backend="numpy", candidates=lists)
    compare(dev, ref, method)


@pytest.mark.parametrize("method", ["mul", "min"])
def test_heavy_tailed_2000(cl_handle, monkeypatch, method):
    """2000 x 2000, one row in every list and 50 rows in 30 % of them: in chunks as in one
    work-item per segment (the reference takes minutes at this size; the one-work-item kernel
    is held to it above and in tests/test_candidates.py)."""
    Xd, Xq, lists = heavy_tailed(2000, 2000, 50, seed=6)
    params = Params(method=method, max_iter=3, tol=0)
    prob, dev = run(cl_handle, Xd, Xq, lists, params)
    assert prob.q.sizes.max() == 2000 and np.sum(prob.q.sizes > split.SPLIT_MIN) >= 50
    monkeypatch.setattr(split, "SPLIT_MIN", 1 << 30)
    _, whole = run(cl_handle, Xd, Xq, lists, params)
    err = np.abs(dev.values.astype(np.float64) - whole.values)
    assert dev.iterations == whole.iterations and err.size == prob.nnz
    if method == "mul":
        assert err.max() < 2e-4
    else:
        assert np.mean(err > 2e-4) <= 2e-3


def test_chunk_size_bounds_the_chunks():
    assert split.chunk_size(10) == split.CHUNK
    n = 46687 * 40
    ch = split.chunk_size(n)
    assert ch * split.MAX_CHUNKS >= n and -(-n // ch) <= split.MAX_CHUNKS
