"""The float64 reference of online ICM (SPEC.md section 8): the protocol of prcl.online, in
numpy, step by step."""
from __future__ import annotations

import numpy as np

from ..calibrate import column_scale
from ..errors import DivergenceError
from ..params import CLIP, DIVERGENCE_THRESHOLD, ROBUST_K, SLOPES_TENTHS, backoff
from ..seqlines import round_half_away
from .baselines import window_zscore


def online_line_offsets(L: int, causal: bool, lag: int):
    """(dcol, drow) of SPEC 3's lines for online use: query offsets d = -(L-1-g) .. g with
    g = 0 (causal) or g = min(lag, L // 2) (centred once L // 2 later queries are in: at the
    answer, a column's line never reaches a query that has not arrived)."""
    g = 0 if causal else min(int(lag), L // 2)
    return shifted_line_offsets(np.arange(-(L - 1 - g), g + 1), 0)


def start_shift(a: int, L: int, causal: bool, lag: int, start_lines: str = "shift") -> int:
    """How many queries forward the lines of the column with absolute query index ``a`` are
    shifted (Plan.start_lines): with "shift", a column whose line (offsets
    :func:`online_line_offsets`) would reach before query 0 is moved forward until it starts
    at query 0, keeping L samples, but never beyond min(lag, L // 2) queries ahead of it (its
    answer is given at the arrival of a + lag; L // 2 is as far as a centred line reaches:
    reaching up to L - 1 ahead made `min` diverge at lag 10); 0 with "truncate", for every
    later column, and for centred lines (they reach that far already)."""
    g = 0 if causal else min(int(lag), L // 2)
    return max(0, min(L - 1 - g - int(a), start_shift_max(L, causal, lag, start_lines)))


def start_shift_max(L: int, causal: bool, lag: int, start_lines: str = "shift") -> int:
    """The largest :func:`start_shift` of a run (query 0's): min(lag, L // 2) minus how far
    the run's lines reach ahead already; 0 with "truncate"."""
    if start_lines != "shift":
        return 0
    g = 0 if causal else min(int(lag), L // 2)
    return max(0, min(int(lag), L // 2) - g)


def shifted_line_offsets(dcol, shift: int):
    """(dcol, drow) of lines whose query offsets are ``dcol + shift`` (SPEC 3's rows:
    round_half_away(slope * d) for each slope)."""
    d = np.asarray(dcol, dtype=np.int64) + int(shift)
    drow = np.array([[round_half_away(p * int(dd), 10) for dd in d] for p in SLOPES_TENTHS],
                    dtype=np.int32)
    return d.astype(np.int32), drow


def line_best(cols, j: int, dcol, drow, mean: bool) -> np.ndarray:
    """The best line through every node of column j of ``cols`` (n columns of M values, oldest
    first): the max over slopes of the sum (mean: the mean) of the in-range samples, query
    offsets dcol and row offsets drow (slopes x offsets); samples outside the n columns or
    0..M-1 dropped."""
    n, M = len(cols), cols[0].shape[0]
    best = np.full(M, -np.inf)
    for srow in drow:
        total, count = np.zeros(M), np.zeros(M)
        for d, o in zip(dcol, srow):
            col = j + int(d)
            if col < 0 or col >= n:
                continue                            # outside the window: dropped
            rows = np.arange(M) + int(o)
            inside = (rows >= 0) & (rows < M)
            total[inside] += cols[col][rows[inside]]
            count += inside
        best = np.maximum(best, total / np.maximum(count, 1.0) if mean else total)
    return best


def calibrate_answer(a, calibrate: str = "max") -> np.ndarray:
    """An answer column as it is given (Plan.calibrate): "max" divides it by its largest value
    where that is positive and at least float32's smallest normal number (else it is left as
    it is); "none" leaves it. Column-local: the ranking inside the column does not change."""
    a = np.asarray(a, dtype=np.float32)
    if calibrate == "max" and a.size:           # SPEC 11's rule, as batch mode's (prcl.calibrate)
        return (a.astype(np.float64) / float(column_scale(np.max(a)))).astype(np.float32)
    return a


def local_zscore(s, R: int = 10) -> np.ndarray:
    """SPEC 7's contrast enhancement of one query column, before its global shift:
    -DD_i = (s_i - mean) / std over rows max(0, i - R//2) .. min(M - 1, i + R//2) (ddof = 1;
    0 where the window is constant or has one row). -DD does not depend on how s was
    normalised (an affine map with positive slope), so it is column-local."""
    return window_zscore(np.asarray(s, dtype=np.float64)[:, None], R)[:, 0]


class _RunningRange:
    """A min-max normalisation whose range is fixed (lo, hi), or the running min / max of the
    values of the first ``until`` updates (None: of every update; then it stays), each update
    counting with its k-th smallest and k-th largest value. scale = 1 / (hi - lo), or 1 while
    the range is a single value. With clip = (a, b) the normalised values are clamped to it."""

    def __init__(self, fixed=None, until=None, clip=None, k=1):
        self.fixed, self.until, self.clip, self.k, self.n = fixed, until, clip, k, 0
        self.lo, self.hi = (None, None) if fixed is None else (float(fixed[0]), float(fixed[1]))

    def update(self, values) -> bool:
        """Take in new values; True if the range changed (never for a fixed range)."""
        v = np.asarray(values, dtype=np.float64)
        if self.fixed is not None or v.size == 0:
            return False
        self.n += 1
        if self.until is not None and self.n > self.until:
            return False
        srt = np.sort(v)                            # the k-th smallest and k-th largest
        k = min(self.k, v.size)
        lo, hi = float(srt[k - 1]), float(srt[v.size - k])
        if self.lo is not None:
            lo, hi = min(lo, self.lo), max(hi, self.hi)
        changed = (lo, hi) != (self.lo, self.hi)
        self.lo, self.hi = lo, hi
        return changed

    @property
    def scale(self) -> float:
        return 1.0 / (self.hi - self.lo) if self.lo is not None and self.hi > self.lo else 1.0

    def __call__(self, x):
        y = (np.asarray(x, dtype=np.float64) - self.lo) * self.scale
        return np.clip(y, *self.clip) if self.clip else y


class OnlineReference:
    """SPEC 8, the protocol of prcl.Online, in float64: ``OnlineReference(D, params, plan)``
    with the run's Params and Plan (prcl.params.make_plan / online_run).

    State: the window of the last W query columns (raw values, iterates), the raw S_q among
    them, running normalisation ranges, the current sequence weight. At the arrival of
    query t (:meth:`add`):

    1. normalisation: S_hat_t = (s_t - lo) / (hi - lo) with the min / max of every s of the
       first W queries, then fixed, S_hat clipped to [0, 1] (``s_adapt="freeze"``), or of
       every s seen so far (``s_adapt="running"``), or a fixed ``s_range`` (clipped: s_clip);
       when the range widens, every stored iterate x (and the far-field sums) is mapped to
       the new units, x -> (x (hi' - lo') + lo' - lo) / (hi - lo). With
       ``enhance="contrast"`` s_t is replaced by its local z-score first (SPEC 7). Q =
       norm(S_q) with the running min / max of every s_q value seen (or ``q_range``, clipped:
       q_clip).
    2. column t joins the window with P = S_hat_t; past W columns the oldest one leaves
       (its final iterate is added to the far-field sums acc1 = sum p, acc2 = sum p^2).
    3. the active columns are the newest A (all columns of the window while t < warmup);
       the others are frozen: fixed values for the lines and the query-side sums.
    4. sweeps (budget: ``sweeps``; ``max_iter`` while t < warmup): one synchronous update of
       the active columns (SPEC 2 from the current iterate); delta = max |S - P| over them;
       delta > 2 (or non-finite) with w > 0 is a divergence (SPEC 4): w backs off, every
       window column returns to its S_hat and the budget restarts; else S is committed and
       delta < tol ends the arrival.
    5. the answer is column t - lag (t >= lag), as :func:`calibrate_answer` gives it
       (``plan.calibrate``: divided by its largest value, by default).

    The factors of an active node (i, j), SPEC 2 with these sets:
    - database side: exactly SPEC 2 (sums over k of column j only);
    - query side: the other window columns l, weights Q_jl and 1 - Q_jl, coefficients
      w / (n_q - 1); with ``q_far`` n_q = max(t + 1, q_count) and the queries that left the
      window count as well, with the assumed similarity qbar = norm(mean of every s_q seen):
      loop + qbar acc1_i (num) and qbar n_out (den), `mul` exclusion + (1 - qbar) acc2_i
      (`min` has no far-field exclusion: it needs the old values); without q_far n_q =
      q_count (fixed: the window alone); n_q at least 2;
    - sequence: SPEC 3's lines with query offsets :func:`online_line_offsets`, shifted forward
      at the stream's start (:func:`start_shift`, ``plan.start_lines``), samples outside the
      window (older than its first or newer than query t) or outside 0..M-1 dropped.
    """

    def __init__(self, D, params, plan, *, R: int = 10, M=None):
        """D: the normalised S_db (M x M, or None); params: the run's prcl.Params; plan: its
        prcl.params.Plan (make_plan), whose s_range / q_range are the ranges in use (None:
        adapted to the stream as plan.s_adapt says; (0, 1) without normalisation, the z-score
        bound with contrast)."""
        self.params, self.plan = params, plan
        self.D = None if D is None else np.asarray(D, dtype=np.float64)
        self.M = self.D.shape[0] if self.D is not None else M
        if self.D is not None:
            n = self.D.shape[0]
            self.D0 = self.D * (1.0 - np.eye(n))                 # sums over k != i
            self.W_db = (1.0 - self.D) * (1.0 - np.eye(n))       # (1 - D_ik), k != i
        self.lag, self.W, self.A, self.K = plan.lag, plan.window, plan.active, plan.sweeps
        self.warmup, self.q_count, self.q_far = plan.warmup, plan.q_count, plan.q_far
        self.enhance, self.R = params.enhance, R
        self.dcol, self.drow = online_line_offsets(params.L, params.causal, plan.lag)
        self.start_lines = plan.start_lines
        self.s_norm = _RunningRange(plan.s_range,
                                    until=None if plan.s_adapt == "running" else self.W,
                                    clip=CLIP if plan.s_clip or plan.s_range is None else None,
                                    k=ROBUST_K)
        self.q_norm = _RunningRange(plan.q_range, clip=(0.0, 1.0) if plan.q_clip else None)
        self.q_sum, self.q_n = 0.0, 0
        self.w = params.w_seq if params.seq else 0.0
        self.backoffs = 0
        self.t = -1
        self.raw, self.P, self.sq = [], [], []     # window columns, oldest first
        self.acc1 = self.acc2 = None
        self.n_out = 0
        self.sweeps_done, self.sweeps_total, self.stopped = [], [], []
        self.use_q = None

    # -- one arrival -----------------------------------------------------------------------
    def add(self, s, s_q=None):
        self.t += 1
        t = self.t
        raw = np.asarray(s, dtype=np.float64)
        if self.enhance == "contrast":
            raw = local_zscore(raw, self.R)
        old = (self.s_norm.lo, self.s_norm.hi, self.s_norm.scale)
        if self.s_norm.update(raw) and old[0] is not None:
            # the stored iterates in the new units: x -> ((x / old scale) + old lo - lo) * scale
            f = lambda x: ((x / old[2]) + old[0] - self.s_norm.lo) * self.s_norm.scale   # noqa: E731
            self.P = [f(p) for p in self.P]
            if self.acc1 is not None:
                a = self.s_norm.scale / old[2]
                b = (old[0] - self.s_norm.lo) * self.s_norm.scale
                self.acc2 = a * a * self.acc2 + 2 * a * b * self.acc1 + b * b * self.n_out
                self.acc1 = a * self.acc1 + b * self.n_out
        prev = min(t, self.W - 1)                   # the previous queries the window keeps
        if self.use_q is None and t > 0:
            self.use_q = s_q is not None
        sq = np.zeros(0)
        if self.use_q and t > 0:
            sq = np.asarray(s_q, dtype=np.float64)[len(s_q) - prev:]
            self.q_norm.update(sq)
            self.q_sum += float(sq.sum())
            self.q_n += sq.size
        self.raw.append(raw)
        self.P.append(self.s_norm(raw))
        self.sq.append(sq)
        if len(self.P) > self.W:
            self.raw.pop(0)
            self.sq.pop(0)
            gone = self.P.pop(0)
            if self.acc1 is None:
                self.acc1, self.acc2 = np.zeros_like(gone), np.zeros_like(gone)
            self.acc1 = self.acc1 + gone
            self.acc2 = self.acc2 + gone ** 2
            self.n_out += 1
        self._optimise()
        if t >= self.lag:
            return calibrate_answer(self.P[len(self.P) - 1 - self.lag], self.plan.calibrate)
        return None

    def flush(self):
        """The answers still pending, oldest first (the last min(lag, t + 1) columns)."""
        k = min(self.lag, self.t + 1)
        return [calibrate_answer(self.P[len(self.P) - k + i], self.plan.calibrate)
                for i in range(k)]

    # -- the sweeps --------------------------------------------------------------------------
    def _Q(self):
        """Normalised Q among the window columns (n x n), 0 on the diagonal; None without S_q."""
        n = len(self.P)
        if not self.use_q or self.q_norm.lo is None:
            return None
        Q = np.zeros((n, n))
        for a in range(n):
            k = min(len(self.sq[a]), a)             # column a's similarities to the k before it
            if k:
                Q[a, a - k:a] = self.q_norm(self.sq[a][len(self.sq[a]) - k:])
        Q = Q + Q.T
        np.fill_diagonal(Q, 0.0)
        return Q

    def _optimise(self):
        p = self.params
        n = len(self.P)
        warm = self.t < self.warmup
        A = n if warm else min(self.A, n)
        act = list(range(n - A, n))
        S_hat = [self.s_norm(r) for r in self.raw]
        Q = self._Q()
        budget = p.max_iter if warm else self.K
        done = total = 0
        delta = np.inf
        while done < budget:
            S = self._sweep(np.array(self.P), Q, act, self.w, S_hat)
            delta = float(np.max(np.abs(S - np.array([self.P[c] for c in act]))))
            done += 1
            total += 1
            if not delta <= DIVERGENCE_THRESHOLD and self.w > 0:
                self.w = backoff(self.w)
                self.backoffs += 1
                self.P = [x.copy() for x in S_hat]
                done = 0
                continue
            if not np.isfinite(delta):
                raise DivergenceError(f"the online iterate became non-finite at query {self.t} "
                                      f"with w_seq = {self.w} and nothing left to back off")
            for k, c in enumerate(act):
                self.P[c] = S[k]
            if delta < p.tol:
                break
        self.sweeps_done.append(done)
        self.sweeps_total.append(total)
        self.stopped.append(bool(delta < p.tol))

    def _shift(self, a: int) -> int:
        """The start shift of the lines of query a (:func:`start_shift` with the run's L,
        causal, lag and start_lines)."""
        return start_shift(a, self.params.L, self.params.causal, self.lag, self.start_lines)

    def _lines(self, j: int, n: int):
        """(dcol, drow) of window column j of n (absolute query index t - n + 1 + j): the
        run's lines, shifted forward at the stream's start (:func:`start_shift`)."""
        sh = self._shift(self.t - n + 1 + j)
        return (self.dcol, self.drow) if sh == 0 else shifted_line_offsets(self.dcol, sh)

    def _sweep(self, Pw, Q, act, w, S_hat, masks=None):
        """One synchronous update of the active columns act (window indices) from Pw (n x M).
        With ``masks`` (window column -> boolean M, the candidates: SPEC 9 online) only the
        candidates are updated (the others keep S_hat) and only candidates enter `min`'s
        comparison sums."""
        p = self.params
        n, M = Pw.shape
        out = np.empty((len(act), M))
        if Q is not None and n > 1:
            nq = max(self.t + 1, self.q_count, 2) if self.q_far else max(self.q_count, 2)
            c_lq, c_eq = p.w_loop_q / (nq - 1), p.w_excl_q / (nq - 1)
            qbar = float(self.q_norm(self.q_sum / self.q_n)) if self.q_n else 0.0
        for k, j in enumerate(act):
            pj = Pw[j]
            a = np.ones(M)
            b = -2.0 * S_hat[j]
            if self.D is not None:                  # SPEC 2, database side: column j only
                c = p.w_loop_db / (M - 1)
                a += c * self.D0.sum(axis=1)
                b += -2.0 * c * (self.D0 @ pj)
                e = p.w_excl_db / (M - 1)
                if p.method == "mul":
                    a += e * (self.W_db @ pj ** 2)
                else:
                    greater = pj[:, None] < pj[None, :]          # p_ij < p_kj
                    if masks is not None:
                        greater &= masks[j][None, :]             # candidates k only
                    a += e * (self.W_db * greater).sum(axis=1)
            if Q is not None and n > 1:             # query side: the other window columns
                for l in range(n):
                    if l == j:
                        continue
                    a += c_lq * Q[j, l]
                    b += -2.0 * c_lq * Q[j, l] * Pw[l]
                    if p.method == "mul":
                        a += c_eq * (1.0 - Q[j, l]) * Pw[l] ** 2
                    else:
                        lt = pj < Pw[l]
                        a += c_eq * (1.0 - Q[j, l]) * (lt if masks is None else lt & masks[l])
                if self.q_far and self.n_out:       # the queries that left the window
                    a += c_lq * qbar * self.n_out
                    b += -2.0 * c_lq * qbar * self.acc1
                    if p.method == "mul":
                        a += c_eq * (1.0 - qbar) * self.acc2
            if w > 0:                               # SPEC 3 lines through (i, j), truncated
                a += w
                b += -2.0 * w * self._line_best(Pw, j)
            out[k] = -b / (2.0 * a) if masks is None else np.where(masks[j], -b / (2.0 * a), S_hat[j])
        return out

    def _line_best(self, Pw, j: int) -> np.ndarray:
        """SPEC 3's best line through every node of window column j of Pw (n x M), with the
        column's lines (:meth:`_lines`) and the run's seq_target."""
        return line_best(Pw, j, *self._lines(j, len(Pw)), mean=self.params.seq_target == "mean")
