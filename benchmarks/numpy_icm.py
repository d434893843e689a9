"""A plain float32 numpy/BLAS implementation of one ICM `mul` iteration (the baseline).

The same iteration prcl runs (SPEC 2 with the seq factor): four GEMMs through numpy's BLAS,
the exclusion sums in the one-pass form, SeqSum by shifted views, s = -b / 2a, delta.
Written the way one would write it in numpy, without prcl's tricks.
"""
from __future__ import annotations

import numpy as np

from prcl.seqlines import line_offsets


class NumpyMul:
    def __init__(self, S_hat, D, Q, w_loop_db=1.0, w_excl_db=20.0, w_loop_q=1.0, w_excl_q=20.0,
                 L=11):
        f = np.float32
        self.shat = np.asarray(S_hat, dtype=f)
        M, N = self.shat.shape
        self.D0 = np.array(D, dtype=f)
        np.fill_diagonal(self.D0, 0)
        self.Q0T = np.array(Q, dtype=f).T.copy()
        np.fill_diagonal(self.Q0T, 0)
        self.c_db, self.e_db = f(w_loop_db / (M - 1)), f(w_excl_db / (M - 1))
        self.c_q, self.e_q = f(w_loop_q / (N - 1)), f(w_excl_q / (N - 1))
        self.a_row = self.c_db * self.D0.sum(axis=1)
        self.a_col = self.c_q * self.Q0T.sum(axis=0)
        dcol, drow = line_offsets(L)
        self.dcol, self.drow = dcol, drow
        self.hr = int(np.abs(drow).max())
        self.hc = int(np.abs(dcol).max())

    def seq_sum(self, P):
        M, N = P.shape
        hr, hc = self.hr, self.hc
        pad = np.zeros((M + 2 * hr, N + 2 * hc), dtype=np.float32)
        pad[hr:hr + M, hc:hc + N] = P
        best = None
        acc = np.empty_like(P)
        for s in range(self.drow.shape[0]):
            acc[...] = 0
            for t, d in enumerate(self.dcol):
                o = self.drow[s, t]
                acc += pad[hr + o:hr + o + M, hc + d:hc + d + N]
            best = acc.copy() if best is None else np.maximum(best, acc, out=best)
        return best

    def step(self, P, w_seq):
        T = P * P
        num = self.shat + self.c_db * (self.D0 @ P) + self.c_q * (P @ self.Q0T)
        den = (1 + self.a_row[:, None] + self.a_col[None, :]
               + self.e_db * (T.sum(axis=0)[None, :] - T - self.D0 @ T)
               + self.e_q * (T.sum(axis=1)[:, None] - T - T @ self.Q0T))
        if w_seq > 0:
            num += np.float32(w_seq) * self.seq_sum(P)
            den += np.float32(w_seq)
        S = num / den
        return S, float(np.abs(S - P).max())
