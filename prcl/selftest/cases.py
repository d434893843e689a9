"""The selftest's paths: every public path of prcl that launches OpenCL kernels, each run on a
small random problem of awkward size on one device and compared with the float64 reference.

A case is a function ``(device, size) -> Check``: ``size`` is (M, N) (primes, M != N; a case
may shrink it, and ``dense.narrow`` runs below one float vector); the Check holds the
device's result, the reference's and the comparison rule. Rules, as in the test suite:
``close`` (max abs error < tol), ``flips`` (`min` is discontinuous: float32 and float64
iterates may decide a comparison of nearly equal values differently, so at most 0.2 % of the
nodes may differ by more than tol), and for candidate runs the same candidate nodes first.
The batch paths run ``preset="paper"`` (SPEC 5 literally: no data-chosen calibration or
candidate mode, so each case runs the path its name says).
OPR, VPR, MCN and Online's candidate mode run on the host (no kernel) and are not cases.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import ann, baselines
from ..ann import CandidateLists
from ..icm import optimize, optimize_descriptors, seqconv
from ..icm.candidates.split import CHUNK, SPLIT_MIN
from ..online import online_replay
from ..validate import l2_normalize_rows

#: float32 device vs float64 reference, after 3 ICM iterations / one baseline pass
TOL_ICM = 2e-4
TOL_BASELINE = 2e-5
MIN_FLIP_FRACTION = 2e-3


@dataclass
class Check:
    got: np.ndarray
    want: np.ndarray
    rule: str = "close"           # close / flips
    tol: float = TOL_ICM
    problem: str = ""             # what differs beyond the values (e.g. candidate nodes)

    def error(self) -> float:
        if self.problem or self.got.shape != self.want.shape:
            return float("inf")
        if self.got.size == 0:
            return 0.0
        err = np.abs(self.got.astype(np.float64) - self.want.astype(np.float64))
        return float(np.nanmax(np.where(np.isfinite(err), err, np.inf)))

    def passed(self) -> bool:
        if self.problem or self.got.shape != self.want.shape or not np.all(np.isfinite(self.got)):
            return False
        if self.got.size == 0:
            return True
        err = np.abs(self.got.astype(np.float64) - self.want.astype(np.float64))
        if self.rule == "flips":
            return bool(np.mean(err > self.tol) <= MIN_FLIP_FRACTION)
        return bool(err.max() < self.tol)


def problem(M, N, seed=0, quantum=None):
    """Random S (M x N) and symmetric S_db / S_q with unit diagonals; ``quantum``: every value
    a multiple of it, with a 0 and a 1 in each matrix (exact in IEEE half after SPEC 1)."""
    rng = np.random.default_rng(seed)
    out = []
    for shape, sym in (((M, N), False), ((M, M), True), ((N, N), True)):
        A = rng.random(shape)
        if sym:
            A = (A + A.T) / 2.0
        if quantum:
            A = np.round(A / quantum) * quantum
            A.flat[1] = 0.0
            if sym:
                A[1, 0] = 0.0
        if sym:
            np.fill_diagonal(A, 1.0)
        out.append(A)
    return out


def descriptors(M, N, d, seed=0):
    """Route-like descriptors: neighbouring rows alike, the queries a noisy shifted copy."""
    rng = np.random.default_rng(seed)
    walk = np.cumsum(rng.standard_normal((max(M, N) + 8, d)), axis=0)
    X_db = walk[:M] + 0.7 * rng.standard_normal((M, d))
    X_q = walk[3:N + 3] + 0.9 * rng.standard_normal((N, d)) + 0.5
    return X_db.astype(np.float32), X_q.astype(np.float32)


def _icm(method):
    return "close" if method == "mul" else "flips"


def _dense(method, device, size, **kw):
    S, S_db, S_q = problem(*size, seed=size[0] * 7 + size[1])
    kw = dict(preset="paper", method=method, max_iter=3, tol=0, **kw)
    dev = optimize(S, S_db, S_q, device=device, **kw)
    ref = optimize(S, S_db, S_q, backend="numpy", **{k: v for k, v in kw.items() if k != "path"})
    return Check(dev.S, ref.S, _icm(method))


def _sparse(dev, ref, method):
    same = (np.array_equal(dev.indptr, ref.indptr) and np.array_equal(dev.rows, ref.rows))
    return Check(dev.values, ref.values if same else dev.values, _icm(method),
                 problem="" if same else "the candidate nodes differ from the reference's")


def dense_path(method, path):
    return lambda device, size: _dense(method, device, size, path=path)


def dense_causal(device, size):
    return _dense("mul", device, size, causal=True)


def dense_narrow(device, size):
    """Below one float vector (N < 4) and one register block (M < 8)."""
    return _dense("min", device, (7, 3))


def dense_half(device, size):
    S, S_db, S_q = problem(*size, seed=5, quantum=1.0 / 1024)
    kw = dict(preset="paper", method="min", max_iter=3, tol=0)
    dev = optimize(S, S_db, S_q, device=device, storage="half", **kw)
    return Check(dev.S, optimize(S, S_db, S_q, backend="numpy", **kw).S, "flips")


def dense_enhance(enhance, method):
    return lambda device, size: _dense(method, device, size, enhance=enhance)


def dense_accelerate(device, size):
    S, S_db, S_q = problem(*size, seed=9)
    kw = dict(preset="paper", method="mul", accelerate=True, max_iter=40)
    dev = optimize(S, S_db, S_q, device=device, **kw)
    return Check(dev.S, optimize(S, S_db, S_q, backend="numpy", **kw).S)


def descriptor_path(method):
    def run(device, size):
        X_db, X_q = descriptors(*size, d=11, seed=2)
        kw = dict(preset="paper", method=method, max_iter=3, tol=0)
        dev = optimize_descriptors(X_db, X_q, device=device, **kw)
        return Check(dev.S, optimize_descriptors(X_db, X_q, backend="numpy", **kw).S, _icm(method))
    return run


def candidates_dense(method):
    def run(device, size):
        S, S_db, S_q = problem(*size, seed=13)
        kw = dict(preset="paper", method=method, max_iter=3, tol=0, candidates=5)
        return _sparse(optimize(S, S_db, S_q, device=device, **kw),
                       optimize(S, S_db, S_q, backend="numpy", **kw), method)
    return run


def candidates_descriptors(method, enhance=None):
    def run(device, size):
        X_db, X_q = descriptors(*size, d=7, seed=3)
        kw = dict(preset="paper", method=method, max_iter=3, tol=0, candidates=4, enhance=enhance)
        return _sparse(optimize_descriptors(X_db, X_q, device=device, **kw),
                       optimize_descriptors(X_db, X_q, backend="numpy", **kw), method)
    return run


def _exact_ranges(X_db, X_q):
    A, B = (l2_normalize_rows(X, "X").astype(np.float64) for X in (X_db, X_q))
    return [(float(G.min()), float(G.max())) for G in (A @ B.T, A @ A.T, B @ B.T)]


def candidates_indexed(method):
    """Caller lists with ranges: the indexed path (kernels/indexed.cl), some lists short."""
    def run(device, size):
        M, N = size
        X_db, X_q = descriptors(M, N, d=9, seed=4)
        rng = np.random.default_rng(4)
        lists = np.array([rng.choice(M, 5, replace=False) for _ in range(N)], dtype=np.int64)
        lists[N // 2, 2:] = -1
        kw = dict(preset="paper", method=method, max_iter=3, tol=0)
        dev = optimize_descriptors(X_db, X_q, device=device, **kw,
                                   candidates=CandidateLists(lists, *_exact_ranges(X_db, X_q)))
        ref = optimize_descriptors(X_db, X_q, backend="numpy", candidates=lists, **kw)
        return _sparse(dev, ref, method)
    return run


def candidates_parts(device, size):
    """A hub row (database row 0 among half the queries' candidates, d = 2): the query side in
    parts, pair weights for the short rows and the descriptors for the long one, in chunks
    (over SPLIT_MIN and 2 CHUNK queries list it: prcl.icm.candidates.split), `min`'s sort of it
    in 3 chunks and 2 merge passes."""
    M, N = size[0], max(size[1], 2 * max(SPLIT_MIN, 2 * CHUNK) + 7)
    rng = np.random.default_rng(8)
    X_db, X_q = rng.standard_normal((M, 2)), rng.standard_normal((N, 2))
    lists = np.stack([rng.choice(np.arange(1, M), size=3, replace=False) for _ in range(N)])
    lists[: N // 2, 0] = 0
    kw = dict(preset="paper", method="min", max_iter=3, tol=0, candidates=lists)
    return _sparse(optimize_descriptors(X_db, X_q, device=device, **kw),
                   optimize_descriptors(X_db, X_q, backend="numpy", **kw), "min")


def candidates_ann(device, size):
    """prcl.ann's lists (exact search at this size) into the indexed path."""
    X_db, X_q = descriptors(*size, d=8, seed=6)
    lists = ann.candidate_lists(X_db, X_q, K=4)
    kw = dict(preset="paper", method="mul", max_iter=3, tol=0)
    dev = optimize_descriptors(X_db, X_q, device=device, candidates=lists, **kw)
    ref = optimize_descriptors(X_db, X_q, backend="numpy", candidates=lists.rows, **kw)
    return _sparse(dev, ref, "mul")


def seqconv_path(device, size):
    S = problem(*size, seed=17)[0]
    return Check(seqconv(S, device=device, causal=True), seqconv(S, backend="numpy", causal=True),
                 tol=TOL_BASELINE)


def baseline(name, **kw):
    def run(device, size):
        S, S_db, S_q = problem(*size, seed=19)
        f = getattr(baselines, name)
        args = (S, S_db, S_q) if name == "delta" else (S,)
        return Check(f(*args, device=device, **kw), f(*args, backend="numpy", **kw),
                     tol=TOL_BASELINE)
    return run


def online_dense(method):
    def run(device, size):
        S, S_db, S_q = problem(*size, seed=23)
        kw = dict(method=method, lag=3)
        dev = online_replay(S, S_db, S_q, device=device, **kw)
        return Check(dev.S, online_replay(S, S_db, S_q, backend="numpy", **kw).S, _icm(method))
    return run


def online_descriptors(device, size):
    X_db, X_q = descriptors(*size, d=10, seed=29)
    kw = dict(method="mul", lag=3)
    dev = online_replay(X_db=X_db, X_q=X_q, device=device, **kw)
    return Check(dev.S, online_replay(X_db=X_db, X_q=X_q, backend="numpy", **kw).S)


#: name -> case, in the order the selftest prints them
CASES = {
    "dense.mul.opencl": dense_path("mul", "opencl"),
    "dense.mul.blas": dense_path("mul", "blas"),
    "dense.min.opencl": dense_path("min", "opencl"),
    "dense.min.blas": dense_path("min", "blas"),
    "dense.causal": dense_causal,
    "dense.narrow": dense_narrow,
    "dense.half": dense_half,
    "dense.enhance.contrast": dense_enhance("contrast", "min"),
    "dense.enhance.seqslam": dense_enhance("seqslam", "mul"),
    "dense.accelerate": dense_accelerate,
    "descriptors.mul": descriptor_path("mul"),
    "descriptors.min": descriptor_path("min"),
    "candidates.dense.mul": candidates_dense("mul"),
    "candidates.dense.min": candidates_dense("min"),
    "candidates.descriptors.mul": candidates_descriptors("mul"),
    "candidates.descriptors.min": candidates_descriptors("min", enhance="contrast"),
    "candidates.indexed.mul": candidates_indexed("mul"),
    "candidates.indexed.min": candidates_indexed("min"),
    "candidates.parts": candidates_parts,
    "candidates.ann": candidates_ann,
    "seqconv": seqconv_path,
    "seqslam": baseline("seqslam"),
    "seqslam.centred": baseline("seqslam", trajectory="centred"),
    "delta": baseline("delta"),
    "diagonal": baseline("diagonal"),
    "online.dense.mul": online_dense("mul"),
    "online.dense.min": online_dense("min"),
    "online.descriptors": online_descriptors,
}
