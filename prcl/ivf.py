"""IVF-flat inner-product search as one GEMM per inverted list (prcl.ann's index="ivf").

faiss's IndexIVFFlat searches query by query: each query reads its nprobe inverted lists
(8,000 vectors of 1 KB at 10^6, nprobe 16), so 10^6 queries move ~8 TB and the search is bound
by memory bandwidth (907 s measured at 10^6 on 2 cores). Here the same search runs list by list:
a block of queries is assigned to its nprobe lists (one GEMM with the centroids, the largest
inner products as faiss's IndexFlatIP quantizer picks them), the queries that probe a list are
gathered and multiplied with the list's vectors in one GEMM (each list is read once per block),
and each query keeps the K best of every probed list, then the K best of those. The probes,
the scanned pairs and so the lists are faiss's (scores within float32 rounding of a different
summation order). :meth:`IVF.extreme` is the range search of SPEC 1's minima: the smallest
inner product over each vector's `nprobe` most anti-aligned lists (what a top-1 search of -y
finds), with only a min over each GEMM block.

The centroids come from the caller (prcl.ann.trained_ivf: faiss's k-means, as
IndexIVFFlat.train); vectors are assigned to their largest-inner-product centroid. Base layer:
faiss is not imported here.
"""
from __future__ import annotations

import contextlib
from concurrent.futures import ThreadPoolExecutor

import numpy as np

#: Queries per block (bounds the block's probe pairs and kept candidates).
BLOCK = 1 << 15
#: Rows per block of the assignment GEMM.
ASSIGN_BLOCK = 1 << 15


def _top(scores: np.ndarray, k: int):
    """(values, columns) of each row's k largest entries, unsorted (all where k >= width)."""
    if k >= scores.shape[1]:
        return scores, np.broadcast_to(np.arange(scores.shape[1]), scores.shape)
    part = np.argpartition(scores, scores.shape[1] - k, axis=1)[:, scores.shape[1] - k:]
    return np.take_along_axis(scores, part, axis=1), part


def _bottom_cols(S: np.ndarray, k: int) -> np.ndarray:
    """Each row's k smallest entries' columns (all where k >= width)."""
    if k >= S.shape[1]:
        return np.broadcast_to(np.arange(S.shape[1]), S.shape)
    return np.argpartition(S, k - 1, axis=1)[:, :k]


def _pairs_by_list(probes: np.ndarray, nlist: int):
    """(query of each pair, pair slot, list pointer): the block's (query, probe) pairs grouped by
    list; pair slot t of query q is q * nprobe + t."""
    flat = probes.ravel()
    order = np.argsort(flat, kind="stable")
    ptr = np.zeros(nlist + 1, dtype=np.int64)
    np.cumsum(np.bincount(flat, minlength=nlist), out=ptr[1:])
    return order // probes.shape[1], order, ptr


def _one_blas_thread():
    """numpy's BLAS on one thread for a block (threadpoolctl, prcl[ann]; without it, as set)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(1, user_api="blas")


class IVF:
    """An inverted-file index on the float32 rows X: centroids C (nlist x d), the rows sorted by
    list (``Xs``, ``ids``, ``ptr``). ``threads``: the workers that scan lists (each on one BLAS
    thread). ``far``: also keep each row's `far` most anti-aligned lists (``far_probes``, for
    :meth:`extreme` of X against itself) from the same quantizer GEMM. ``labels``: the rows'
    lists where the caller has them (a search's first probes)."""

    def __init__(self, X: np.ndarray, centroids: np.ndarray, threads: int = 1, far: int = 0,
                 labels: np.ndarray | None = None):
        self.C = np.ascontiguousarray(centroids, dtype=np.float32)
        self.nlist, self.d = self.C.shape
        self.threads = max(1, int(threads))
        self.far_probes = None
        if labels is None or far:
            lab, _, self.far_probes = self.quantize(X, 0, far)
        if labels is not None:
            lab = np.asarray(labels, dtype=np.int64)
        self.ids = np.argsort(lab, kind="stable")
        self.ptr = np.zeros(self.nlist + 1, dtype=np.int64)
        np.cumsum(np.bincount(lab, minlength=self.nlist), out=self.ptr[1:])
        self.Xs = np.ascontiguousarray(X[self.ids])

    def quantize(self, Y: np.ndarray, nprobe: int = 0, far: int = 0):
        """(lists, probes, far probes) of the rows Y from one GEMM with the centroids: each
        row's largest-inner-product list (ties to the lower list), its nprobe lists of largest
        and its `far` lists of smallest inner product (None where 0)."""
        n = Y.shape[0]
        nprobe, far = min(int(nprobe), self.nlist), min(int(far), self.nlist)
        lab = np.empty(n, dtype=np.int64)
        near = np.empty((n, nprobe), dtype=np.int64) if nprobe else None
        farp = np.empty((n, far), dtype=np.int64) if far else None
        for a in range(0, n, ASSIGN_BLOCK):
            S = Y[a:a + ASSIGN_BLOCK] @ self.C.T
            lab[a:a + S.shape[0]] = np.argmax(S, axis=1)
            if nprobe:
                near[a:a + S.shape[0]] = _bottom_cols(-S, nprobe)
            if far:
                farp[a:a + S.shape[0]] = _bottom_cols(S, far)
        return lab, near, farp

    def _scan(self, Y, probes, per_list):
        """per_list(l, queries of the pairs, pair slots, G) for every list l probed by the
        block, where G = the gathered queries times the list's vectors (q_l x n_l)."""
        qof, slot, ptr = _pairs_by_list(probes, self.nlist)
        todo = [l for l in np.flatnonzero(np.diff(ptr)) if self.ptr[l + 1] > self.ptr[l]]

        def one(l):
            a, b = ptr[l], ptr[l + 1]
            q = qof[a:b]
            per_list(l, q, slot[a:b], Y[q] @ self.Xs[self.ptr[l]:self.ptr[l + 1]].T)

        # the GEMMs are small (q_l x d x n_l): BLAS threads cost more than they give (9 vs 72
        # GFLOP/s measured at 830 x 256 x 158), so each worker runs its lists on one BLAS thread
        with _one_blas_thread():
            if self.threads == 1 or len(todo) < 2:
                for l in todo:
                    one(l)
            else:
                with ThreadPoolExecutor(self.threads) as ex:
                    list(ex.map(one, todo))

    def search(self, Y: np.ndarray, K: int, nprobe: int, far: int = 0):
        """(scores N x K float32, rows N x K int64, lists N, far probes N x far or None): each
        query's K best database rows over its nprobe lists, best first (equal scores: the lower
        row first, but which of several rows tied at a list's K-th score is kept is not
        specified); -inf / -1 where fewer were scanned. The queries' own lists and `far` most
        anti-aligned lists come from the same quantizer GEMM."""
        N = Y.shape[0]
        nprobe = min(int(nprobe), self.nlist)
        D = np.full((N, K), -np.inf, dtype=np.float32)
        I = np.full((N, K), -1, dtype=np.int64)
        far = min(int(far), self.nlist)
        lab = np.empty(N, dtype=np.int64)
        farp = np.empty((N, far), dtype=np.int64) if far else None
        for j0 in range(0, N, BLOCK):
            Yb = np.ascontiguousarray(Y[j0:j0 + BLOCK])
            B = Yb.shape[0]
            lb, pr, fb = self.quantize(Yb, nprobe, far)
            lab[j0:j0 + B] = lb
            if far:
                farp[j0:j0 + B] = fb
            kd = np.full((B * nprobe, K), -np.inf, dtype=np.float32)
            ki = np.full((B * nprobe, K), -1, dtype=np.int64)

            def keep(l, q, slots, G):
                v, c = _top(G, K)
                kd[slots, :v.shape[1]] = v
                ki[slots, :v.shape[1]] = self.ids[self.ptr[l] + c]

            self._scan(Yb, pr, keep)
            kd = kd.reshape(B, nprobe * K)
            ki = ki.reshape(B, nprobe * K)
            v, c = _top(kd, K)
            r = np.take_along_axis(ki, c, axis=1)
            o = np.lexsort((r, -v), axis=1)
            D[j0:j0 + B] = np.take_along_axis(v, o, axis=1)
            I[j0:j0 + B] = np.where(np.isfinite(D[j0:j0 + B]), np.take_along_axis(r, o, axis=1), -1)
        return D, I, lab, farp

    def extreme(self, Y: np.ndarray, far_probes: np.ndarray) -> float:
        """min of y . x over each row y's given anti-aligned lists (what the top-1 of a search of
        -y in those lists finds, negated), the smallest over all rows of Y."""
        lo = np.inf
        for j0 in range(0, Y.shape[0], BLOCK):
            Yb = np.ascontiguousarray(Y[j0:j0 + BLOCK])
            mins = []
            self._scan(Yb, far_probes[j0:j0 + BLOCK], lambda l, q, s, G: mins.append(float(G.min())))
            if mins:
                lo = min(lo, min(mins))
        return lo
