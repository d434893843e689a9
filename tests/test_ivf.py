"""prcl.ivf (index="ivf"'s list-by-list GEMM scan): the lists against a float64 model of an
IVF-flat search over the probed lists, against faiss's own IndexIVFFlat on the same centroids,
the anti-aligned range search against its model, blocks and workers that change nothing, and
SPEC 1's ranges from it: AP on the packaged Nordland357 descriptors as with the exact ranges."""
import numpy as np
import pytest

import prcl
from prcl import ann, ivf
from prcl.validate import l2_normalize_rows


def data(M, N, d, seed=0, centres=30):
    rng = np.random.default_rng(seed)
    C = rng.standard_normal((centres, d)).astype(np.float32)
    A = C[rng.integers(0, centres, M)] + 0.5 * rng.standard_normal((M, d)).astype(np.float32)
    B = C[rng.integers(0, centres, N)] + 0.6 * rng.standard_normal((N, d)).astype(np.float32)
    return l2_normalize_rows(A, "a"), l2_normalize_rows(B, "b")


def index(A, nlist, seed=0, threads=1):
    rng = np.random.default_rng(seed)
    return ivf.IVF(A, A[rng.choice(A.shape[0], nlist, replace=False)], threads=threads)


def model(ix, A, B, K, nprobe, far=False):
    """float64: each query's probed lists (as the index picks them), the rows in them, the K
    best (ties to the lower row); far: the min over the anti-aligned lists instead."""
    lab = ix.quantize(A)[0]
    _, near, farp = ix.quantize(B, nprobe, nprobe)
    probes = farp if far else near
    S = B.astype(np.float64) @ A.astype(np.float64).T
    rows, gaps, lo = [], [], np.inf
    for j in range(B.shape[0]):
        idx = np.flatnonzero(np.isin(lab, probes[j]))
        if far:
            lo = min(lo, S[j, idx].min())
            continue
        o = idx[np.lexsort((idx, -S[j, idx]))]
        r = np.full(K, -1)
        r[:min(K, o.size)] = o[:K]
        rows.append(r)
        gaps.append(S[j, o[K - 1]] - S[j, o[K]] if o.size > K else np.inf)
    return lo if far else (np.array(rows), np.array(gaps))


@pytest.mark.parametrize("M,N,d,K,nlist,nprobe", [(1009, 211, 13, 7, 23, 3), (613, 97, 32, 40, 41, 2),
                                                  (300, 151, 8, 1, 5, 5)])
def test_search_is_the_scan_of_the_probed_lists(M, N, d, K, nlist, nprobe, monkeypatch):
    A, B = data(M, N, d, seed=M)
    monkeypatch.setattr(ivf, "BLOCK", 64)            # several query blocks
    ix = index(A, nlist)
    D, I, lab, _ = ix.search(B, K, nprobe)
    np.testing.assert_array_equal(lab, np.argmax(B @ ix.C.T, axis=1))
    want, gaps = model(ix, A, B, K, nprobe)
    clear = gaps > 1e-5                              # no float32 near-tie at the K-th row
    assert clear.mean() > 0.9
    np.testing.assert_array_equal(I[clear], want[clear])
    np.testing.assert_array_equal(I == -1, want == -1)     # short probed lists: -1 padding
    S = B.astype(np.float64) @ A.astype(np.float64).T
    ok = I >= 0
    np.testing.assert_allclose(D[ok], np.take_along_axis(S, np.where(ok, I, 0), axis=1)[ok], atol=2e-6)
    assert np.all(D[:, :-1] >= D[:, 1:])                               # best first
    assert np.all(np.isneginf(D[~ok]))


def test_extreme_is_the_min_over_the_anti_aligned_lists(monkeypatch):
    A, B = data(1201, 307, 16, seed=5)
    monkeypatch.setattr(ivf, "BLOCK", 100)
    ix = index(A, 31)
    for nprobe in (1, 4):
        far = ix.search(B, 3, 2, far=nprobe)[3]
        np.testing.assert_array_equal(far, ix.quantize(B, 0, nprobe)[2])
        assert ix.extreme(B, far) == pytest.approx(model(ix, A, B, 0, nprobe, far=True), abs=2e-6)
    # every list scanned: the exact minimum of S
    exact = float((B.astype(np.float64) @ A.astype(np.float64).T).min())
    assert ix.extreme(B, ix.quantize(B, 0, 31)[2]) == pytest.approx(exact, abs=2e-6)
    # the index's own rows' anti-aligned lists: the Gram minimum's estimate
    own = ivf.IVF(A, ix.C, far=4)
    np.testing.assert_array_equal(own.far_probes, ix.quantize(A, 0, 4)[2])
    G = A.astype(np.float64) @ A.astype(np.float64).T
    lab = own.quantize(A)[0]
    want = min(G[i, np.isin(lab, own.far_probes[i])].min() for i in range(A.shape[0]))
    assert own.extreme(A, own.far_probes) == pytest.approx(want, abs=2e-6)


def test_workers_and_blocks_change_nothing(monkeypatch):
    A, B = data(2003, 419, 24, seed=2)
    one = index(A, 37, threads=1)
    two = index(A, 37, threads=2)
    D1, I1, _, f1 = one.search(B, 9, 4, far=3)
    D2, I2, _, f2 = two.search(B, 9, 4, far=3)
    monkeypatch.setattr(ivf, "BLOCK", 50)
    D3, I3, _, _ = one.search(B, 9, 4)
    np.testing.assert_array_equal(I2, I1)          # workers: the same GEMMs, bit for bit
    np.testing.assert_array_equal(D2, D1)
    np.testing.assert_array_equal(I3, I1)          # other blocks: other GEMM shapes, BLAS rounding
    np.testing.assert_allclose(D3, D1, atol=1e-6)
    assert one.extreme(B, f1) == two.extreme(B, f2)


def test_gemm_scan_finds_faiss_ivf_lists():
    """scan="gemm" and faiss's IndexIVFFlat (scan="faiss") train the same centroids and probe
    the same lists: the same lists, the same S and database ranges; the query range (from the
    database's centroids here, from an index on X_q there) is an inner estimate of the exact."""
    rng = np.random.default_rng(7)
    X_db = rng.standard_normal((3001, 24)).astype(np.float32) + 0.5
    X_q = X_db[rng.integers(0, 3001, 701)] + 0.7 * rng.standard_normal((701, 24)).astype(np.float32)
    g = ann.candidate_lists(X_db, X_q, 9, index="ivf", nprobe=6)
    f = ann.candidate_lists(X_db, X_q, 9, index="ivf", nprobe=6, scan="faiss")
    assert ann.candidate_recall(g, f.rows) > 0.999
    assert (g.rows == f.rows).all(axis=1).mean() > 0.99
    np.testing.assert_allclose(g.s_range, f.s_range, atol=2e-6)
    np.testing.assert_allclose(g.db_range, f.db_range, atol=2e-6)
    B = l2_normalize_rows(X_q, "b")
    q_exact = float((B.astype(np.float64) @ B.T.astype(np.float64)).min())
    assert q_exact - 1e-5 <= g.q_range[0] < q_exact + 0.1
    assert g.q_range[1] == pytest.approx(1.0, abs=1e-5)
    with pytest.raises(prcl.InputError, match="scan must be"):
        ann.candidate_lists(X_db, X_q, 3, index="ivf", scan="blas")


def test_ranges_from_the_scan_keep_nordland_ap():
    """SPEC 1 with the ivf scan's ranges (inner estimates of the extremes) instead of the exact
    ones: on the packaged Nordland357 descriptors (2048-D NetVLAD-like) the same lists give the
    same AP within 0.005, both methods."""
    from prcl import metrics
    z = np.load(prcl.io.packaged_path("nordland357_spring__winter"))
    X_db, X_q, GT = z["D_db"], z["D_q"], z["GThard"]
    ex = ann.candidate_lists(X_db, X_q, 10, index="exact")
    iv = ann.candidate_lists(X_db, X_q, 10, index="ivf", nprobe=9)   # 9 lists: every one probed
    np.testing.assert_array_equal(iv.rows, ex.rows)
    assert iv.s_range[0] >= ex.s_range[0] - 1e-5 and iv.db_range[0] >= ex.db_range[0] - 1e-5
    one = ann.candidate_lists(X_db, X_q, 10, index="ivf", nprobe=9, range_nprobe=1)
    # here the anti-aligned lists hold the extremes, even one list of 40
    fine = ann.candidate_lists(X_db, X_q, 10, index="ivf", nlist=40, nprobe=40, range_nprobe=1)
    for r in ("s_range", "db_range", "q_range"):
        np.testing.assert_allclose(getattr(fine, r), getattr(ex, r), atol=2e-6)

    def ap(cl, method):
        r = prcl.optimize_descriptors(X_db, X_q, candidates=prcl.CandidateLists(
            ex.rows, cl.s_range, cl.db_range, cl.q_range, M=357), method=method, preset="paper")
        return metrics.average_precision(r, GT)

    loose = prcl.CandidateLists(ex.rows, (-1.0, 1.0), (-1.0, 1.0), (-1.0, 1.0))
    for method in ("min", "mul"):
        want = ap(ex, method)
        for cl in (iv, one):
            assert abs(ap(cl, method) - want) < 0.005, (method, cl, want)
        # the ranges matter: Cauchy-Schwarz's bounds (-1, 1) instead of the extremes move AP
        assert abs(ap(loose, method) - want) > 0.005, method
