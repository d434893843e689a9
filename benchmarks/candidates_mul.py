"""Candidate `mul` (SPEC.md section 9): which exclusion rule keeps it from collapsing. Runs
candidate ICM in float64 under several rules for `mul`'s exclusion factor and prints AP (SPEC 9's
metric on the sparse result), calibrated AP (each query's stored values divided by their
largest, SPEC 11) and recall@1, on the four packaged matrices and on generated routes
(benchmarks/gen.py route_inputs; kind "shift" is the scale bars' generator).

    python benchmarks/candidates_mul.py                 # packaged + shift routes at 3000^2
    python benchmarks/candidates_mul.py --size 1000 --kinds shift loops --seeds 0 1
    python benchmarks/candidates_mul.py --check         # the fast stepper against masked_step

The rules (``mul`` unless named otherwise; loop sums always run over every node, frozen ones at
S_hat, with the dense divisors, as SPEC 9 says):

- ``all``: SPEC 9 as it stands: the exclusion sums run over ALL k != i (l != j), frozen
  nodes at S_hat, divisors M - 1, N - 1;
- ``cand``: the exclusion sums run over the candidates only (frozen nodes add nothing, as for
  `min`), divisors M - 1, N - 1;
- ``cand/n``: as ``cand``, divided by the count of the other candidates of the column
  (database side) or of the row (query side) instead;
- ``local``: loop AND exclusion sums over the candidates only, divisors M - 1, N - 1;
- ``floor``: the exclusion sums over all nodes, a frozen node (k, j) at column j's lowest
  candidate value of the iterate (what SPEC 9's dense output stores there; `min` likewise counts
  frozen nodes as less similar than every candidate), divisors M - 1, N - 1;
- ``min``: SPEC 9's `min` (the comparison sums over the candidates only).

The stepper here is exact float64 (checked against prcl.reference.candidates.masked_step by
--check) but touches only the candidates: the sums over frozen nodes are computed once, the
iterations use each column's and each row's candidate pairs and each candidate's lines.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy import sparse as sp

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from common import machine_line  # noqa: E402
from gen import route_inputs  # noqa: E402

import prcl  # noqa: E402
from prcl import metrics  # noqa: E402
from prcl.icm.loop import run_icm  # noqa: E402
from prcl.params import Params, resolve  # noqa: E402
from prcl.reference.candidates import (CandidateReferenceStepper, candidate_mask,  # noqa: E402
                                       masked_step, sparse_arrays)
from prcl.reference.icm import normalize  # noqa: E402
from prcl.seqlines import line_offsets  # noqa: E402

DATA = Path(prcl.__file__).resolve().parent / "data"
RULES = ("all", "cand", "cand/n", "local", "floor", "min")
CHUNK = 4096


def _rowdots(A, B, ia, ib, square=False):
    """(A[ia[n]] . B[:, ib[n]]) for every n (B squared elementwise where square), in chunks."""
    out = np.empty(len(ia))
    for s in range(0, len(ia), CHUNK):
        Bc = B[:, ib[s:s + CHUNK]].T
        out[s:s + CHUNK] = np.einsum("nk,nk->n", A[ia[s:s + CHUNK]], Bc ** 2 if square else Bc)
    return out


def _pairs(groups, X):
    """COO (n, m, X[key_n, key_m]) over the pairs n != m of every group (a list of (node ids,
    keys); keys are distinct within a group, so no pair is on X's diagonal)."""
    ns, ms, ws = [], [], []
    for nodes, keys in groups:
        if len(nodes) < 2:
            continue
        a, b = np.meshgrid(np.arange(len(nodes)), np.arange(len(nodes)), indexing="ij")
        off = a != b
        ns.append(nodes[a[off]])
        ms.append(nodes[b[off]])
        ws.append(X[keys[a[off]], keys[b[off]]])
    if not ns:
        z = np.zeros(0, dtype=np.int64)
        return z, z, np.zeros(0)
    return np.concatenate(ns), np.concatenate(ms), np.concatenate(ws)


class FastCandidateStepper:
    """Exact float64 candidate ICM on the candidates only (the shared host loop drives it).
    The sums over frozen nodes are per-node dot products with D / Q computed once (their
    diagonals taken out), so no dense copy of D, Q or of the line sums is made."""

    name = "numpy float64 (candidates only)"

    def __init__(self, S_hat, D, Q, mask, params: Params, rule: str):
        self.p, self.rule = params, rule
        M, N = S_hat.shape
        self.indptr, self.rows, _ = sparse_arrays(mask, S_hat)
        r = self.rows
        c = np.repeat(np.arange(N), np.diff(self.indptr))
        self.cols, nnz = c, len(r)
        s0 = self.s0 = S_hat[r, c]
        dD, dQ = np.diag(D), np.diag(Q)
        mat = lambda t, w: sp.csr_matrix((w, (t[0], t[1])), shape=(nnz, nnz))
        colgroups = [(np.arange(self.indptr[j], self.indptr[j + 1]),
                      r[self.indptr[j]:self.indptr[j + 1]]) for j in range(N)]
        byrow = np.argsort(r, kind="stable")
        rptr = np.searchsorted(r[byrow], np.arange(M + 1))
        rowgroups = [(byrow[rptr[i]:rptr[i + 1]], c[byrow[rptr[i]:rptr[i + 1]]]) for i in range(M)]
        self.cdb = np.full(nnz, params.w_loop_db / (M - 1))
        self.cq = np.full(nnz, params.w_loop_q / (N - 1))
        self.edb = np.full(nnz, params.w_excl_db / (M - 1))
        self.eq = np.full(nnz, params.w_excl_q / (N - 1))
        if rule == "cand/n":
            self.edb = params.w_excl_db / np.maximum(np.diff(self.indptr)[c] - 1, 1)
            self.eq = params.w_excl_q / np.maximum(np.diff(rptr)[r] - 1, 1)
        pd, pq = _pairs(colgroups, D), _pairs(rowgroups, Q)
        self.Ad, self.Aq = mat(pd, pd[2]), mat(pq, pq[2])
        self.Wd_coo, self.Wq_coo = (pd[0], pd[1], 1.0 - pd[2]), (pq[0], pq[1], 1.0 - pq[2])
        self.Wd, self.Wq = mat(pd, 1.0 - pd[2]), mat(pq, 1.0 - pq[2])
        if rule == "local":        # loop sums over the candidates only: no frozen part
            self.Ld0 = self.Lq0 = np.zeros(nnz)
            self.dD = np.asarray(self.Ad.sum(axis=1)).ravel()
            self.dQ = np.asarray(self.Aq.sum(axis=1)).ravel()
        else:                      # sum_{k != i} D_ik s_kj, sum_{l != j} Q_jl s_il at S_hat
            self.Ld0 = _rowdots(D, S_hat, r, c) - dD[r] * s0
            self.Lq0 = _rowdots(S_hat, Q.T, r, c) - dQ[c] * s0
            self.dD, self.dQ = (D.sum(axis=1) - dD)[r], (Q.sum(axis=1) - dQ)[c]
        if rule == "floor":        # (1 - D_ik) summed over column j's frozen k
            self.fd = (M - D.sum(axis=1) - 1.0 + dD)[r] - np.asarray(self.Wd.sum(axis=1)).ravel()
            self.Q, self.dQfull = Q, dQ
        if rule == "all":          # sum_{k != i} (1 - D_ik) s_kj^2, its query-side twin
            s2 = s0 ** 2
            self.Ed0 = ((S_hat ** 2).sum(axis=0)[c] - _rowdots(D, S_hat, r, c, True)
                        - s2 * (1.0 - dD[r]))
            self.Eq0 = ((S_hat ** 2).sum(axis=1)[r] - _rowdots(S_hat ** 2, Q.T, r, c)
                        - s2 * (1.0 - dQ[c]))
        # SeqSum's lines: the S_hat sums through each candidate and the candidates on them
        node = np.full((M, N), -1, dtype=np.int32)
        node[r, c] = np.arange(nnz)
        dcol, drow = line_offsets(params.L, params.causal)
        self.base, self.R = [], []
        for s in range(drow.shape[0]):
            base, ns, ms = np.zeros(nnz), [], []
            for t in range(dcol.shape[0]):
                rr, cc = r + drow[s, t], c + dcol[t]
                ok = np.nonzero((rr >= 0) & (rr < M) & (cc >= 0) & (cc < N))[0]
                base[ok] += S_hat[rr[ok], cc[ok]]
                m = node[rr[ok], cc[ok]]
                ns.append(ok[m >= 0])
                ms.append(m[m >= 0])
            ns, ms = np.concatenate(ns), np.concatenate(ms)
            self.base.append(base)
            self.R.append(mat((ns, ms), np.ones(len(ns))))
        self.reset()

    def reset(self):
        self.P = self.s0.copy()
        self.H = None

    def step(self, w_seq: float) -> float:
        p, P = self.p, self.P
        y = P - self.s0
        z = P if self.rule == "local" else y
        num = (self.s0 + self.cdb * (self.Ld0 + self.Ad @ z) + self.cq * (self.Lq0 + self.Aq @ z))
        a = 1.0 + self.cdb * self.dD + self.cq * self.dQ
        if self.rule == "all":
            y2 = P ** 2 - self.s0 ** 2
            a = a + self.edb * (self.Ed0 + self.Wd @ y2) + self.eq * (self.Eq0 + self.Wq @ y2)
        elif self.rule == "floor":
            f2 = np.minimum.reduceat(P, self.indptr[:-1]) ** 2     # every column has candidates
            wf2 = f2.sum() - f2 - self.Q @ f2 + self.dQfull * f2     # sum_{l != j} (1 - Q_jl) f_l^2
            a = (a + self.edb * (self.Wd @ P ** 2 + self.fd * f2[self.cols])
                 + self.eq * (wf2[self.cols] + self.Wq @ (P ** 2 - f2[self.cols])))
        elif self.rule in ("cand", "cand/n", "local"):
            a = a + self.edb * (self.Wd @ P ** 2) + self.eq * (self.Wq @ P ** 2)
        else:                                     # min: strict comparisons with candidates
            for (n, m, w), e in ((self.Wd_coo, self.edb), (self.Wq_coo, self.eq)):
                a = a + e * np.bincount(n, w * (P[n] < P[m]), minlength=len(P))
        if p.seq and w_seq > 0:
            target = np.max([b + R @ y for b, R in zip(self.base, self.R)], axis=0)
            num = num + w_seq * target
            a = a + w_seq
        self.S = num / a
        return float(np.max(np.abs(self.S - P))) if len(P) else 0.0

    def commit(self):
        self.H, self.P = self.P, self.S

    def extrapolate(self, omega):
        self.H, self.P = self.P, omega * self.S + (1.0 - omega) * self.H

    def result(self):
        return self.indptr, self.rows, self.P.astype(np.float32)

    def close(self):
        pass


def problem(S, S_db, S_q, K, lists=None, L=11):
    """(S_hat, D, Q, mask) of SPEC 9: candidate_mask's rule, or the mask of lists = (indptr,
    rows) of a SparseResult (the device's candidates, for sizes where the float64 SeqConv of
    candidate_mask is too slow here)."""
    S_hat, D, Q = (normalize(X, n) for X, n in ((S, "S"), (S_db, "S_db"), (S_q, "S_q")))
    if lists is None:
        return S_hat, D, Q, candidate_mask(S_hat, K, L)
    indptr, rows = lists
    mask = np.zeros(S_hat.shape, dtype=bool)
    mask[rows, np.repeat(np.arange(S_hat.shape[1]), np.diff(indptr))] = True
    return S_hat, D, Q, mask


def run(prob, rule, params=None):
    S_hat, D, Q, mask = prob
    params = resolve(params, {"method": "min" if rule == "min" else "mul"})
    st = FastCandidateStepper(S_hat, D, Q, mask, params, rule)
    iterations, converged, w, backoffs, delta = run_icm(st, params)
    indptr, rows, values = st.result()
    return prcl.SparseResult(shape=S_hat.shape, indptr=indptr, rows=rows, values=values,
                             iterations=iterations, converged=converged, w_seq=w,
                             backoffs=backoffs, delta=delta)


def calibrated(res):
    """SPEC 11 by hand: each query's stored values divided by their largest (if positive)."""
    mx = np.full(res.shape[1], 1.0)
    for j in range(res.shape[1]):
        v = res.values[res.indptr[j]:res.indptr[j + 1]]
        if v.size and v.max() > 0:
            mx[j] = v.max()
    out = prcl.SparseResult(shape=res.shape, indptr=res.indptr, rows=res.rows,
                            values=(res.values / np.repeat(mx, np.diff(res.indptr))))
    return out


def _dense_variant(P, S_hat, mask, D, Q, params, rule):
    """The update of a `mul` rule in dense float64 (the check's independent form): masked_step
    without exclusion gives -b / 2 a0; the rule's exclusion sums E, from the full iterate with
    the frozen nodes at the value the rule gives them, make it -b / 2 (a0 + E)."""
    M, N = P.shape
    s0 = masked_step(P, S_hat, mask, D, Q, resolve(params, {"w_excl_db": 0, "w_excl_q": 0}))
    D0, Q0 = D * (1 - np.eye(M)), Q * (1 - np.eye(N))
    a0 = (1 + params.w_loop_db / (M - 1) * D0.sum(axis=1)[:, None]
          + params.w_loop_q / (N - 1) * Q0.sum(axis=1)[None, :] + params.w_seq)
    Wd, Wq = (1 - D) * (1 - np.eye(M)), (1 - Q) * (1 - np.eye(N))
    if rule == "all":
        F = P
    elif rule == "floor":
        F = np.where(mask, P, np.where(mask, P, np.inf).min(axis=0)[None, :])
    else:
        F = np.where(mask, P, 0.0)
    ed = np.full((M, N), params.w_excl_db / (M - 1))
    eq = np.full((M, N), params.w_excl_q / (N - 1))
    if rule == "cand/n":
        ed = params.w_excl_db / np.maximum(mask.sum(axis=0, keepdims=True) - 1, 1) + 0 * ed
        eq = params.w_excl_q / np.maximum(mask.sum(axis=1, keepdims=True) - 1, 1) + 0 * eq
    E = ed * (Wd @ F ** 2) + eq * (F ** 2 @ Wq.T)
    return np.where(mask, s0 * a0 / (a0 + E), S_hat)


def check_errors(M=61, N=47, K=5, seed=3) -> dict:
    """{rule: max |fast - dense float64|} of one update on a random problem of awkward size:
    masked_step (the reference) for `all` and `min`, _dense_variant for the other `mul` rules
    (`local` changes the loop sums too and is not checked); "run all" / "run min": a whole run of
    the shared host loop against CandidateReferenceStepper."""
    rng = np.random.default_rng(seed)
    S = rng.random((M, N))
    A, B = rng.random((M, M)), rng.random((N, N))
    S_hat, D, Q, mask = prob = problem(S, A + A.T, B + B.T, K)
    errs = {}
    P = np.where(mask, S_hat * rng.uniform(0.3, 1.2, S_hat.shape), S_hat)
    for rule in RULES:
        params = resolve(None, {"method": "min" if rule == "min" else "mul"})
        st = FastCandidateStepper(S_hat, D, Q, mask, params, rule)
        st.P = P[st.rows, st.cols]
        st.step(params.w_seq)
        ref = (masked_step(P, S_hat, mask, D, Q, params) if rule in ("all", "min") else
               None if rule == "local" else _dense_variant(P, S_hat, mask, D, Q, params, rule))
        if ref is not None:
            errs[rule] = float(np.max(np.abs(st.S - ref[st.rows, st.cols])))
    for rule in ("all", "min"):
        res = run(prob, rule)
        params = resolve(None, {"method": "min" if rule == "min" else "mul"})
        ref = CandidateReferenceStepper(S_hat, D, Q, mask, params)
        iterations = run_icm(ref, params)[0]
        errs[f"run {rule}"] = (float(np.max(np.abs(res.values - ref.result()[2])))
                               + abs(iterations - res.iterations))
    return errs


def check():
    for rule, err in check_errors().items():
        print(f"{rule:8s}: max |fast - dense float64| = {err:.3g}")


def datasets(args):
    for f in [] if args.no_packaged else sorted(DATA.glob("*.npz")):
        z = np.load(f)
        name = (f.stem.replace("gardenspoint_", "GP ").replace("nordland357_", "Nordland357 ")
                .replace("__", " / ").replace("_", "-"))
        yield name, (z["S"], z["S_db"], z["S_q"]), z["GThard"], z["GTsoft"]
    for kind in args.kinds:
        for seed in args.seeds:
            S, S_db, S_q, hard, soft = route_inputs(args.size, args.size, kind, seed, args.noise)
            yield (f"{kind} {args.size}^2 seed {seed} noise {args.noise:g}", (S, S_db, S_q),
                   hard, soft)


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=3000)
    ap.add_argument("--kinds", nargs="*", default=["shift"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--noise", type=float, default=1.0, help="route_inputs' query noise scale")
    ap.add_argument("--rules", nargs="+", default=list(RULES), choices=RULES)
    ap.add_argument("-K", type=int, default=25)
    ap.add_argument("--no-packaged", action="store_true")
    ap.add_argument("--check", action="store_true")
    ap.add_argument("--device-lists", action="store_true",
                    help="take the candidates from the OpenCL path (its float32 SeqConv) instead "
                         "of candidate_mask's float64 one: for sizes where that is too slow")
    args = ap.parse_args()
    print(f"# candidate ICM, float64, K={args.K}; {machine_line()}")
    if args.check:
        check()
        return
    head = ["dataset"] + [f"{r} {m}" for r in args.rules for m in ("AP", "cal AP", "R@1", "it.")]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for name, mats, hard, soft in datasets(args):
        t0 = time.perf_counter()
        lists = None
        if args.device_lists:
            r = prcl.optimize(*mats, candidates=args.K, method="min", max_iter=1)
            lists = (r.indptr, r.rows)
        prob = problem(*mats, args.K, lists)
        del mats
        cells = [name]
        for rule in args.rules:
            res = run(prob, rule)
            cells += [f"{metrics.average_precision(res, hard, soft):.3f}",
                      f"{metrics.average_precision(calibrated(res), hard, soft):.3f}",
                      f"{metrics.recall_at_k(res, hard, 1, soft):.3f}",
                      f"{res.iterations}{'' if res.converged else '*'}"]
        print("| " + " | ".join(cells) + f" |   ({time.perf_counter() - t0:.0f} s)", flush=True)
    print("(it.: iterations; * = not converged within max_iter)")


if __name__ == "__main__":
    main()
