"""Candidate lists for SPEC 9 from a nearest-neighbour index: 10^6 x 10^6 without an M x N pass.

- :class:`CandidateLists`: the caller's (or an index's) N x K' candidate rows (-1 = none) with
  the normalisation ranges of SPEC 1 as raw cosine similarities of the L2-normalised
  descriptors: ``s_range`` = (min, max) of X_db X_q^T, ``db_range`` / ``q_range`` = (min, max)
  of X_db X_db^T / X_q X_q^T (diagonal included). ``prcl.optimize_descriptors(X_db, X_q,
  candidates=CandidateLists(...))`` then runs the pass-free path (prcl.icm.indexed): no M x N
  pass at all where the ranges are given.
- :func:`candidate_lists`: the K best database rows of every query by inner product and the
  ranges from searches: max S = the largest top-1 score, min S = -(the largest top-1 score of
  a search of -X_q), min of X X^T = -(the largest top-1 score of a search of -X in X's own
  index), max of X X^T = max |x|^2 (Cauchy-Schwarz). index="exact" is a blocked float32 GEMM
  (no faiss; ties to the lower row), "ivf" / "hnsw" are faiss indices (``pip install
  prcl[ann]``, faiss-cpu; "ivf" scans its lists as GEMMs, prcl.ivf, where those searches
  are the minima over each vector's most anti-aligned lists from the same quantizer GEMMs, the
  queries' own range in the database's lists), "auto" exact up to EXACT_MAX_PAIRS pairs, else
  ivf. An approximate
  index may miss a true neighbour (the lists are then what it found) and its ranges may be
  narrower than the exact ones (normalisation is then by the range it found: the same affine
  map on every value, stored as the lists' ranges).

Base layer: faiss is imported inside the functions that use it.
"""
from __future__ import annotations

import math
import os
import time

import numpy as np

from .errors import InputError
from .ivf import IVF
from .validate import descriptor_pair

INDEXES = ("auto", "exact", "ivf", "hnsw")
#: How index="ivf" scans its lists (candidate_lists' scan=).
SCANS = ("gemm", "faiss")
#: index="auto": exact (blocked GEMM) up to this many M x N pairs, else ivf.
EXACT_MAX_PAIRS = 4e9
#: Floats per block of the exact search's GEMM blocks.
EXACT_BLOCK_FLOATS = 1 << 24
#: Queries per faiss search call (bounds its distance / label arrays).
SEARCH_CHUNK = 1 << 16


def _range(r, name):
    if r is None:
        return None
    try:
        lo, hi = (float(v) for v in r)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a (min, max) pair of numbers or None, got {r!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise InputError(f"{name} must be finite, got ({lo}, {hi})")
    if not hi > lo:
        raise InputError(f"{name} = ({lo:g}, {hi:g}): max must exceed min (a constant matrix "
                         "cannot be min-max normalised, SPEC 1)")
    return lo, hi


def check_lists(rows, M: int | None = None, N: int | None = None) -> np.ndarray:
    """N x K' int64 candidate rows (-1 = none), checked: 2-D integer array, entries >= -1 (and
    < M where M is given), no row twice in a query's list, N rows where N is given (also the
    check of candidates= lists, prcl.reference.candidates.resolve_candidates)."""
    try:
        lists = np.asarray(rows)
    except Exception as e:
        raise InputError(f"candidate lists cannot be read as an array: {e}") from None
    if lists.dtype.kind not in "iu":
        raise InputError(f"candidate lists must be an integer array (database rows, -1 for none), "
                         f"got dtype {lists.dtype}")
    if lists.ndim != 2:
        raise InputError(f"candidate lists must be N x K' (one row of database rows per query), "
                         f"got shape {lists.shape}")
    if N is not None and lists.shape[0] != N:
        raise InputError(f"candidate lists must be N x K' = {N} x K' (one row of database rows per "
                         f"query), got shape {lists.shape}")
    lists = lists.astype(np.int64, copy=False)
    bad = (lists < -1) if M is None else ((lists < -1) | (lists >= M))
    if bad.any():
        j, t = np.argwhere(bad)[0]
        where = "-1 for none" if M is None else f"database rows are 0..{M - 1}, -1 for none"
        raise InputError(f"candidate lists: row {lists[j, t]} of query {j} is out of range ({where})")
    srt = np.sort(lists, axis=1)
    dup = (srt[:, 1:] == srt[:, :-1]) & (srt[:, 1:] >= 0)
    if dup.any():
        j, t = np.argwhere(dup)[0]
        raise InputError(f"candidate lists: query {j} names database row {srt[j, t + 1]} twice")
    return lists


class CandidateLists:
    """N x K' candidate database rows per query (-1 = none) and the normalisation ranges (raw
    similarities of the L2-normalised descriptors; None: not known).

    ``M``: the database size, where known (rows are checked against it here; otherwise when the
    lists are used)."""

    def __init__(self, rows, s_range=None, db_range=None, q_range=None, M: int | None = None):
        self.M = None if M is None else int(M)
        self.rows = check_lists(rows, self.M)
        self.s_range = _range(s_range, "s_range")
        self.db_range = _range(db_range, "db_range")
        self.q_range = _range(q_range, "q_range")

    @property
    def N(self) -> int:
        return self.rows.shape[0]

    @property
    def K(self) -> int:
        return self.rows.shape[1]

    def checked(self, M: int, N: int) -> np.ndarray:
        """The rows, checked against an M x N problem."""
        return check_lists(self.rows, M, N)

    def __repr__(self):
        return (f"CandidateLists({self.N} x {self.K}, s_range={self.s_range}, "
                f"db_range={self.db_range}, q_range={self.q_range})")


# ------------------------------------------------------------------------------- searches


def exact_topk(X, Y, K: int, block: int | None = None):
    """(scores N x K float32, rows N x K int64): for every row y of Y the K rows of X of largest
    x . y (float32 GEMM blocks), best first, ties to the lower row; K > len(X) pads with -1 /
    -inf."""
    M, N = X.shape[0], Y.shape[0]
    k = min(K, M)
    if block is None:
        block = max(1, min(N, EXACT_BLOCK_FLOATS // max(M, 1)))
    scores = np.full((N, K), -np.inf, dtype=np.float32)
    rows = np.full((N, K), -1, dtype=np.int64)
    for j0 in range(0, N, block):
        S = Y[j0:j0 + block] @ X.T                            # b x M
        if k < M:
            part = np.argpartition(-S, k - 1, axis=1)[:, :k]
            kth = np.take_along_axis(S, part, axis=1).min(axis=1)
            # every row tied with the k-th value competes (ties to the lower row)
            cand = S >= kth[:, None]
            for q in range(S.shape[0]):
                idx = np.flatnonzero(cand[q])
                o = np.lexsort((idx, -S[q, idx]))[:k]
                rows[j0 + q, :k] = idx[o]
                scores[j0 + q, :k] = S[q, idx[o]]
        else:
            o = np.lexsort((np.broadcast_to(np.arange(M), S.shape), -S), axis=1)
            rows[j0:j0 + S.shape[0], :k] = o
            scores[j0:j0 + S.shape[0], :k] = np.take_along_axis(S, o, axis=1)
    return scores, rows


def _exact_max(X, Y, block=None) -> float:
    """max of X Y^T (float32 GEMM blocks)."""
    hi = -math.inf
    if block is None:
        block = max(1, min(Y.shape[0], EXACT_BLOCK_FLOATS // max(X.shape[0], 1)))
    for j0 in range(0, Y.shape[0], block):
        hi = max(hi, float((Y[j0:j0 + block] @ X.T).max()))
    return hi


def _faiss():
    try:
        import faiss
    except ImportError:
        raise InputError("index='ivf' / 'hnsw' need faiss: pip install 'prcl[ann]' (faiss-cpu), "
                         "or use index='exact'") from None
    return faiss


def build_index(X, index: str, nlist: int | None = None, nprobe: int | None = None,
                hnsw_m: int = 32, ef_search: int | None = None, train_max: int = 1 << 17,
                seed: int = 0):
    """A faiss inner-product index on the float32 rows X ("ivf": IndexIVFFlat, nlist ~ 2
    sqrt(n) lists (at most n / 39: faiss' training rule), nprobe 16 by default, trained on at
    most train_max rows; "hnsw": IndexHNSWFlat)."""
    faiss = _faiss()
    n, d = X.shape
    if index == "ivf":
        nlist = ivf_nlist(n, nlist)
        idx = trained_ivf(X, nlist, train_max, seed)
        idx.add(X)
        idx.nprobe = int(min(nlist, nprobe or 16))
        return idx
    if index == "hnsw":
        idx = faiss.IndexHNSWFlat(d, int(hnsw_m), faiss.METRIC_INNER_PRODUCT)
        idx.hnsw.efConstruction = 80
        idx.add(X)
        idx.hnsw.efSearch = int(ef_search or 128)
        return idx
    raise InputError(f"index must be one of {', '.join(INDEXES)}, got {index!r}")


def trained_ivf(X, nlist: int, train_max: int = 1 << 17, seed: int = 0):
    """A faiss IndexIVFFlat (inner product, nlist lists) trained on at most train_max of the
    rows X (a seeded sample), nothing added: the centroids of index="ivf" for both scans."""
    faiss = _faiss()
    n, d = X.shape
    idx = faiss.IndexIVFFlat(faiss.IndexFlatIP(d), d, int(nlist), faiss.METRIC_INNER_PRODUCT)
    rng = np.random.default_rng(seed)
    train = X if n <= train_max else X[np.sort(rng.choice(n, train_max, replace=False))]
    idx.train(np.ascontiguousarray(train))
    return idx


def _sq_max(X) -> float:
    """max |x|^2 over the rows: the max of X X^T (its diagonal, Cauchy-Schwarz)."""
    return float(np.max(np.einsum("ij,ij->i", X, X)))


def search_threads(threads: int | None = None) -> int:
    """The threads faiss's searches use: ``threads``, or every core this process may run on."""
    if threads is None:
        try:
            return max(1, len(os.sched_getaffinity(0)))
        except AttributeError:               # not Linux
            return max(1, os.cpu_count() or 1)
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise InputError(f"threads must be a count >= 1 or None, got {threads!r}")
    return int(threads)


class _Threads:
    """faiss's OpenMP threads set for a block of searches, the caller's setting restored after."""

    def __init__(self, faiss, n):
        self.faiss, self.n = faiss, n

    def __enter__(self):
        self.before = self.faiss.omp_get_max_threads()
        self.faiss.omp_set_num_threads(self.n)

    def __exit__(self, *exc):
        self.faiss.omp_set_num_threads(self.before)


def _search(idx, Y, K):
    """(scores, rows int64) of a faiss search in chunks of queries; missing results -1."""
    N = Y.shape[0]
    D = np.empty((N, K), dtype=np.float32)
    I = np.empty((N, K), dtype=np.int64)
    for j0 in range(0, N, SEARCH_CHUNK):
        d_, i_ = idx.search(np.ascontiguousarray(Y[j0:j0 + SEARCH_CHUNK]), K)
        D[j0:j0 + d_.shape[0]], I[j0:j0 + d_.shape[0]] = d_, i_
    return D, I


def _top1_max(D, I) -> float:
    ok = I[:, 0] >= 0
    if not ok.any():
        raise InputError("the index found no neighbour for any query")
    return float(D[ok, 0].max())


def candidate_lists(X_db, X_q, K: int = 25, index: str = "auto", ranges: bool = True,
                    gram: bool = True, nlist: int | None = None, nprobe: int | None = None,
                    hnsw_m: int = 32, ef_search: int | None = None, timings: dict | None = None,
                    seed: int = 0, range_nprobe: int | None = 4,
                    threads: int | None = None, scan: str = "gemm") -> CandidateLists:
    """CandidateLists for prcl.optimize_descriptors: the K database rows of largest cosine
    similarity for each query (rows ascending are not required: each list is best first, ties
    to the lower row in the exact mode) and, with ``ranges``, s_range from two searches (the
    queries and their negatives); with ``gram`` also db_range and q_range (a search of -X_db in
    the database index, an index on X_q searched with -X_q; max = max |x|^2). timings: a dict
    that receives each phase's seconds. range_nprobe: the ivf index's nprobe for the range
    searches (top-1 of -X_q, -X_db, -X_q; None: as the lists' search). threads: faiss's OpenMP
    threads for the index builds and searches (None: every core this process may use; faiss
    splits each search call's queries over them). scan (index="ivf"): "gemm" (prcl.ivf: the
    inverted lists scanned one GEMM per list for a block of queries; the query side's range
    uses the database's centroids) or "faiss" (faiss's IndexIVFFlat, query by query; a second
    index trained on X_q for its range)."""
    if isinstance(K, bool) or not isinstance(K, (int, np.integer)) or K < 1:
        raise InputError(f"K must be a count >= 1, got {K!r}")
    if index not in INDEXES:
        raise InputError(f"index must be one of {', '.join(INDEXES)}, got {index!r}")
    if scan not in SCANS:
        raise InputError(f"scan must be one of {', '.join(SCANS)}, got {scan!r}")
    threads = search_threads(threads)
    t = time.perf_counter()
    tm = {} if timings is None else timings

    def tick(name):
        nonlocal t
        tm[name] = tm.get(name, 0.0) + time.perf_counter() - t
        t = time.perf_counter()

    A, B = descriptor_pair(X_db, X_q)
    M, N = A.shape[0], B.shape[0]
    if index == "auto":
        index = "exact" if float(M) * N <= EXACT_MAX_PAIRS else "ivf"
    tick("ann: normalise")
    K = int(K)
    s_range = db_range = q_range = None
    if index == "exact":
        _, rows = exact_topk(A, B, K)
        tick("ann: search")
        if ranges:
            s_range = (-_exact_max(A, -B), _exact_max(A, B))
        if gram:
            db_range = (-_exact_max(A, -A), _sq_max(A))
            q_range = (-_exact_max(B, -B), _sq_max(B))
        tick("ann: ranges")
        return CandidateLists(rows, s_range, db_range, q_range, M=M)
    with _Threads(_faiss(), threads):
        if index == "ivf" and scan == "gemm":
            return _gemm_lists(A, B, K, ranges, gram, range_nprobe, tick, threads,
                               nlist=nlist, nprobe=nprobe, seed=seed)
        return _index_lists(A, B, K, index, ranges, gram, range_nprobe, tick,
                            dict(nlist=nlist, nprobe=nprobe, hnsw_m=hnsw_m, ef_search=ef_search,
                                 seed=seed))


def _gemm_lists(A, B, K, ranges, gram, range_nprobe, tick, threads, nlist, nprobe,
                seed) -> CandidateLists:
    """candidate_lists' ivf part with prcl.ivf's list-by-list GEMM scans: the same probes and
    scanned pairs as faiss's IndexIVFFlat on the same centroids."""
    M, N = A.shape[0], B.shape[0]
    s_range = db_range = q_range = None
    nl = ivf_nlist(M, nlist)
    nprobe = int(min(nl, nprobe or 16))
    rn = int(min(nl, range_nprobe or nprobe)) if (ranges or gram) else 0
    trained = trained_ivf(A, nl, seed=seed)       # kept alive: it owns its quantizer
    ivf = IVF(A, trained.quantizer.reconstruct_n(0, nl), threads=threads, far=rn if gram else 0)
    del trained
    tick("ann: database index")
    Dq, rows, lab_q, far_q = ivf.search(B, min(K, M), nprobe, far=rn)
    if K > M:
        rows = np.hstack([rows, np.full((N, K - M), -1, dtype=np.int64)])
    tick("ann: search")
    if ranges:
        s_range = (ivf.extreme(B, far_q), _top1_max(Dq, rows))
        tick("ann: S range")
    if gram:
        db_range = (ivf.extreme(A, ivf.far_probes), _sq_max(A))
        C = ivf.C
        del ivf                                   # the database's sorted copy
        # the queries in the database's lists (their first probes), searched as X_db was
        q_range = (IVF(B, C, threads=threads, labels=lab_q).extreme(B, far_q),
                   _sq_max(B))
        tick("ann: Gram ranges")
    return CandidateLists(rows, s_range, db_range, q_range, M=M)


def ivf_nlist(n: int, nlist: int | None = None) -> int:
    """The ivf index's list count: nlist, or ~ 2 sqrt(n) (at most n / 39: faiss's training
    rule)."""
    return int(nlist or max(1, min(n // 39, int(2 * math.sqrt(n)))))


def _index_lists(A, B, K, index, ranges, gram, range_nprobe, tick, kw) -> CandidateLists:
    """candidate_lists' faiss part: the database index, the lists' search and the ranges."""
    M, N = A.shape[0], B.shape[0]
    s_range = db_range = q_range = None
    idx = build_index(A, index, **kw)
    tick("ann: database index")
    Dq, rows = _search(idx, B, min(K, M))
    if K > M:
        rows = np.hstack([rows, np.full((N, K - M), -1, dtype=np.int64)])
    tick("ann: search")

    def narrow(ix):
        if index == "ivf" and range_nprobe:
            ix.nprobe = int(min(ix.nlist, range_nprobe))
        return ix

    if ranges or gram:
        narrow(idx)
    if ranges:
        hi = _top1_max(Dq, rows)
        D_, I_ = _search(idx, -B, 1)
        s_range = (-_top1_max(D_, I_), hi)
        tick("ann: S range")
    if gram:
        D_, I_ = _search(idx, -A, 1)
        db_range = (-_top1_max(D_, I_), _sq_max(A))
        del idx
        qidx = narrow(build_index(B, index, **kw))
        D_, I_ = _search(qidx, -B, 1)
        q_range = (-_top1_max(D_, I_), _sq_max(B))
        tick("ann: Gram ranges")
    # faiss may repeat a row or return -1 where lists are short: keep each row's first listing
    rows = _dedupe(rows)
    return CandidateLists(rows, s_range, db_range, q_range, M=M)


def _dedupe(rows: np.ndarray) -> np.ndarray:
    srt = np.sort(rows, axis=1, kind="stable")
    if not ((srt[:, 1:] == srt[:, :-1]) & (srt[:, 1:] >= 0)).any():
        return rows
    out = rows.copy()
    for j in np.flatnonzero(((srt[:, 1:] == srt[:, :-1]) & (srt[:, 1:] >= 0)).any(axis=1)):
        seen = set()
        for t, r in enumerate(out[j]):
            if r >= 0 and r in seen:
                out[j, t] = -1
            seen.add(int(r))
    return out


def candidate_recall(lists, reference) -> float:
    """The fraction of the reference's candidate nodes (N x K'' rows, -1 = none; or
    (indptr, rows) of a SparseResult-like object) that ``lists`` names."""
    L = lists.rows if isinstance(lists, CandidateLists) else np.asarray(lists)
    if hasattr(reference, "indptr"):
        indptr, rr = np.asarray(reference.indptr), np.asarray(reference.rows)
        cols = np.repeat(np.arange(indptr.size - 1), np.diff(indptr))
    else:
        R = np.asarray(reference)
        cols, t = np.nonzero(R >= 0)
        rr = R[cols, t]
    jj, tt = np.nonzero(L >= 0)
    M = int(max(L.max(initial=0), rr.max(initial=0))) + 1
    have = np.unique(jj.astype(np.int64) * M + L[jj, tt])
    want = cols.astype(np.int64) * M + rr
    if want.size == 0:
        return 1.0
    return float(np.isin(want, have).mean())
