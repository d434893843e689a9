"""MCN (Neubert, Schubert, Protzel, "A neurologically inspired sequence processing model for
mobile robot place recognition", RA-L 4(4) 2019): SPEC.md section 10's minicolumn network on
the descriptors. Stochastic: the output is a deterministic function of ``seed``.

Pipeline: sLSBH codes of the descriptors, the database pass through the network *with*
learning, the query pass *without*, then S[i, j] = the Jaccard similarity |W_i ∩ W_j| /
|W_i ∪ W_j| of the winner cells of database image i and query j (higher = better).

The paper's text is not in this repository; where it is silent the public ports decide, and
every choice is written here (RA-L = the 2019 network as re-implemented in Python by
Rick0514/VPR_SMCN, main/MCN.py + main/utils.py; KI = cappizzino/MCN-in-Python, the 2018
KI-conference "simplified higher order sequence memory" the 2019 network grew from):

sLSBH (sparsified locality-sensitive binary hashing)
- y = x P with P a d x 4096 standard normal matrix, each column of unit length (Gaussian
  hyperplanes as KI's ``np.random.normal``; the RA-L port draws ``np.random.rand`` -- uniform,
  all positive -- which is no LSH; its P is also normalised by rows in one script and by
  columns in another: columns here). The descriptors are used as given (a positive scale of x
  changes no ranking; they are not centred).
- 8192 bits: bit k (k < 4096) for the round(0.25 * 4096) = 1024 largest y_k, bit 4096 + k for
  the 1024 smallest (RA-L's getLSBH with new_dims = 8192, s = 0.25): 2048 ones, 25 %. Ties in
  y: the lower index first (the ports' argsort / value matching leaves them open).
- An all-zero descriptor is an InputError (every y_k = 0: its code would be arbitrary).

Network (RA-L's parameters: probAddCon 0.05, nCellPerCol 32, nConPerCol 200, minColActivity
0.75 -- the RA-L port notes 0.65 for NetVLAD, 0.75 for AlexNet; 0.75 here, ``min_col_activity``
sets it --, nColPerPattern 50, kActiveCol 100). State: the minicolumns, each with 200
feed-forward inputs (indices into the code, repeats allowed) and 32 cells; per cell the set of
cells it predicts; P, the cells predicted for the next step. One step on code x:
1. activity of column c = (number of its inputs set in x) / 200; the k = 100 most active
   columns (ties: the lower column index; fewer if fewer exist).
2. learning: the active columns are those of the k with activity > 0.75 (strict); then
   max(0, 50 - their number) new columns are created, each with 200 inputs drawn uniformly
   with replacement from the set bits of x, and are active too. Inference: the k columns are
   active, nothing is created (RA-L; KI's earlier network took every column above a count
   threshold and created columns only below k_min = 1).
3. for each active column, in ascending column order: if some of its cells were predicted
   (in the previous step's P) those cells win and each activates its predictions into P;
   else the column *bursts*: every cell activates its predictions, and the winner is --
   learning: the cell with the fewest outgoing connections, a cell that won in the previous
   step counting 32 more, ties drawn uniformly (no draw for a single candidate); inference:
   every cell with at least one outgoing connection ("used" cells), or one cell drawn
   uniformly if there is none (RA-L).
4. learning only: for every previous winner p and current winner w in another column (pairs
   in the order p, then w, over the winner lists in step 3's order): if no cell of p's column
   predicts w yet, or a uniform draw is <= 0.05, p gets the connection p -> w (once). "Yet"
   includes this step's earlier pairs. Same-column pairs are skipped (RA-L; KI does not skip
   them). Then every cell of every bursting column activates its predictions again (the new
   connections included) into P.
5. The query pass starts with no context: P and the previous winners are emptied after the
   database pass (RA-L's resetPredP intends this; in the port it is overwritten by the next
   step's bookkeeping, so the end of the database leaks into the first query).
Random draws, all from ``numpy.random.default_rng(seed)``, in this order: P; then per step the
new columns' inputs (one ``integers(0, n_set, (n_new, 200))`` call), the burst ties in column
order (``integers(0, n_candidates)``), the learning draws in pair order (``random()``, one per
pair whose connection exists) -- and per query the inference bursts without used cells.

How this runs fast: the column activities are one gather of the code over an (n_cols x 200)
input table (int16); the winner pairs of step 4 are handled as arrays (a pair's key
(column of p, w); "exists" = in the set of keys before the step, or an earlier pair of the step
has the key); the draws of one step are one ``random(n)`` call (the same numbers as n single
calls); winner sets become sparse rows and the Jaccard matrix is one sparse product. The work
per step is O(200 n_cols) for the activities plus O(winner pairs); n_cols grows by up to 50
per database image. ``backend="numpy"`` runs the plain loops of prcl.reference.mcn instead.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..errors import InputError
from ..params import _count, _number
from ..reference.mcn import MCNParams, n_set, project, projection_matrix
from ..reference.mcn import mcn as reference_mcn
from ..validate import as_matrix, check_backend, min_max_finite


def check_params(n_proj, sparsity, n_cells, n_con, min_col_activity, n_col_per_pattern,
                 k_active, p_add_con) -> MCNParams:
    """MCNParams from checked values (InputError naming the bad one)."""
    sparsity = float(_number("sparsity", sparsity, minimum=0.0, strict=True))
    if sparsity > 0.5:
        raise InputError(f"sparsity must be <= 0.5 (largest and smallest must not overlap), got {sparsity!r}")
    min_col_activity = float(_number("min_col_activity", min_col_activity, minimum=0.0))
    if min_col_activity >= 1.0:
        raise InputError(f"min_col_activity must be < 1 (a fraction of the inputs), got {min_col_activity!r}")
    p_add_con = float(_number("p_add_con", p_add_con, minimum=0.0))
    if p_add_con > 1.0:
        raise InputError(f"p_add_con must be a probability in [0, 1], got {p_add_con!r}")
    return MCNParams(n_proj=_count("n_proj", n_proj), sparsity=sparsity,
                     n_cells=_count("n_cells", n_cells), n_con=_count("n_con", n_con),
                     min_col_activity=min_col_activity,
                     n_col_per_pattern=_count("n_col_per_pattern", n_col_per_pattern),
                     k_active=_count("k_active", k_active), p_add_con=p_add_con)


def check_seed(seed) -> int:
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be an integer >= 0, got {seed!r}")
    return int(seed)


def check_mcn_descriptors(X_db, X_q):
    X_db, X_q = as_matrix(X_db, "X_db"), as_matrix(X_q, "X_q")
    if X_q.shape[1] != X_db.shape[1]:
        raise InputError(f"X_q has descriptors of width {X_q.shape[1]} but X_db's are {X_db.shape[1]} wide")
    for X, name in ((X_db, "X_db"), (X_q, "X_q")):
        min_max_finite(X, name)
        zero = ~np.any(np.asarray(X) != 0, axis=1)
        if zero.any():
            raise InputError(f"{name} row {int(np.flatnonzero(zero)[0])} is an all-zero descriptor: "
                             "its sLSBH code would be arbitrary (every projection is 0)")
    return X_db, X_q


def slsbh(Y, params: MCNParams) -> np.ndarray:
    """sLSBH codes of projected descriptors Y (rows): the n largest -> first half, the n
    smallest -> second half, ties to the lower index (a stable sort)."""
    Y = np.asarray(Y, dtype=np.float64)
    R, n_proj = Y.shape
    n = n_set(params)
    B = np.zeros((R, 2 * n_proj), dtype=bool)
    rows = np.arange(R)[:, None]
    B[rows, np.argsort(-Y, axis=1, kind="stable")[:, :n]] = True
    B[rows, n_proj + np.argsort(Y, axis=1, kind="stable")[:, :n]] = True
    return B


#: Columns per frozen block of the activity computation (see Network).
BLOCK_COLS = 4096


class Network:
    """MCN's minicolumn network (the rules: the module docstring). ``step(code, learn)``
    returns the winner cells (global index column * n_cells + cell) as an int64 array.

    Activities: the inputs of every BLOCK_COLS columns, once complete, become a sparse
    (bits x columns) count matrix, whose rows at the code's set bits are summed (a quarter of
    the inputs touched); the columns since the last complete block are a gather of the code
    over their input table. Connections: per cell a list of the cells it predicts (created on
    the first one), its length in ``n_out``; the (column, cell) keys in a set."""

    def __init__(self, params: MCNParams, rng, n_bits: int):
        self.p, self.rng = params, rng
        self.n_bits = n_bits
        self.n_cols = 0
        dt = np.int16 if n_bits <= np.iinfo(np.int16).max else np.int32
        self.FF = np.zeros((256, params.n_con), dtype=dt)
        self.blocks = []                            # sparse (bits x BLOCK_COLS) input counts
        self.conn = {}                              # cell -> list of the cells it predicts
        self.n_out = np.zeros(256 * params.n_cells, dtype=np.int64)
        self.keys = set()                           # column * 2^40 + cell with a connection
        self.P = np.zeros(256 * params.n_cells, dtype=bool)
        self.winners = np.zeros(0, dtype=np.int64)

    def reset_context(self):
        self.P = np.zeros(self.P.shape[0], dtype=bool)
        self.winners = np.zeros(0, dtype=np.int64)

    def _grow(self, n_new):
        need = self.n_cols + n_new
        if need > self.FF.shape[0]:
            cap = max(need, 2 * self.FF.shape[0])
            FF = np.zeros((cap, self.FF.shape[1]), dtype=self.FF.dtype)
            FF[:self.n_cols] = self.FF[:self.n_cols]
            self.FF = FF
            n_out = np.zeros(cap * self.p.n_cells, dtype=np.int64)
            n_out[:self.n_out.shape[0]] = self.n_out
            self.n_out = n_out

    def _freeze(self):
        """Turn every complete BLOCK_COLS columns into a sparse count matrix."""
        while self.n_cols - len(self.blocks) * BLOCK_COLS >= BLOCK_COLS:
            c0 = len(self.blocks) * BLOCK_COLS
            F = self.FF[c0:c0 + BLOCK_COLS]
            cols = np.repeat(np.arange(BLOCK_COLS), F.shape[1])
            self.blocks.append(sp.csr_matrix(
                (np.ones(F.size, dtype=np.float32), (F.ravel().astype(np.int64), cols)),
                shape=(self.n_bits, BLOCK_COLS)))

    def activities(self, code: np.ndarray) -> np.ndarray:
        """Number of set inputs of each column (int64, n_cols)."""
        parts = []
        idx = np.flatnonzero(code)
        for B in self.blocks:
            parts.append(np.asarray(B[idx].sum(axis=0)).ravel())
        c0 = len(self.blocks) * BLOCK_COLS
        if self.n_cols > c0:
            parts.append(np.count_nonzero(code[self.FF[c0:self.n_cols]], axis=1))
        if not parts:
            return np.zeros(0, dtype=np.int64)
        return np.concatenate(parts).astype(np.int64)

    def _activate(self, cells, P) -> None:
        """P[every cell predicted by one of cells] = True."""
        conn = self.conn
        lists = [conn[c] for c in cells if c in conn]
        if lists:
            P[np.concatenate(lists) if len(lists) > 1 else lists[0]] = True

    def step(self, code: np.ndarray, learn: bool) -> np.ndarray:
        p, nc, rng = self.p, self.p.n_cells, self.rng
        prev_P, prev_winners = self.P, self.winners
        n = self.n_cols
        counts = self.activities(code)
        if n > p.k_active:
            key = counts * n + (n - 1 - np.arange(n))            # unique, larger = better
            top = np.sort(np.argpartition(key, n - p.k_active)[n - p.k_active:])
        else:
            top = np.arange(n)
        if learn:
            active = top[counts[top] / p.n_con > p.min_col_activity]
            n_new = max(0, p.n_col_per_pattern - active.size)
            if n_new:
                nz = np.flatnonzero(code)
                draws = rng.integers(0, nz.size, size=(n_new, p.n_con))
                self._grow(n_new)
                self.FF[n:n + n_new] = nz[draws]
                self.n_cols += n_new
                active = np.concatenate([active, np.arange(n, n + n_new)])
                self._freeze()
        else:
            active = top
        size = self.FF.shape[0] * nc
        P = np.zeros(size, dtype=bool)
        if prev_P.shape[0] < size:
            prev_P = np.concatenate([prev_P, np.zeros(size - prev_P.shape[0], dtype=bool)])
        cells = active[:, None] * nc + np.arange(nc)[None, :]     # n_active x nc
        predicted = prev_P[cells]
        has_pred = predicted.any(axis=1)
        n_out = self.n_out[cells]
        if learn and prev_winners.size:
            inhibit = np.zeros(size, dtype=np.int64)
            inhibit[prev_winners] = nc
            n_out = n_out + inhibit[cells]
        winners, to_activate, bursted = [], [], []
        for r, c in enumerate(active.tolist()):
            base = c * nc
            if has_pred[r]:
                ks = np.flatnonzero(predicted[r]) + base
                to_activate.append(ks)
                winners.append(ks)
                continue
            bursted.append(r)
            if learn:
                row = n_out[r]
                cand = np.flatnonzero(row == row.min())
                k = cand[0] if cand.size == 1 else cand[int(rng.integers(0, cand.size))]
                winners.append(np.array([base + k]))
            else:
                used = np.flatnonzero(n_out[r] > 0)
                if used.size:
                    winners.append(used + base)
                else:
                    winners.append(np.array([base + int(rng.integers(0, nc))]))
        burst_cells = cells[bursted].ravel()
        first = [burst_cells] + to_activate
        self._activate(np.concatenate(first).tolist(), P)
        winners = np.concatenate(winners).astype(np.int64) if winners else np.zeros(0, np.int64)
        if learn:
            self._learn(prev_winners, winners)
            self._activate(burst_cells.tolist(), P)
        self.P, self.winners = P, winners
        return winners

    def _learn(self, prev_winners: np.ndarray, winners: np.ndarray) -> None:
        """Step 4 for every (previous winner, winner) pair at once."""
        if not prev_winners.size or not winners.size:
            return
        nc = self.p.n_cells
        PW = np.repeat(prev_winners, winners.size)
        CW = np.tile(winners, prev_winners.size)
        PC = PW // nc
        keep = PC != CW // nc
        PW, CW, PC = PW[keep], CW[keep], PC[keep]
        if not PW.size:
            return
        keys = PC * (1 << 40) + CW
        known = self.keys
        before = np.fromiter((k in known for k in keys.tolist()), dtype=bool, count=keys.size)
        first = np.zeros(keys.size, dtype=bool)
        first[np.unique(keys, return_index=True)[1]] = True
        exists = before | ~first
        add = ~exists
        n_draw = int(exists.sum())
        if n_draw:
            add[exists] = self.rng.random(n_draw) <= self.p.p_add_con
        if not add.any():
            return
        fresh = ~exists[add]                        # a new key: the edge cannot exist yet
        PW, CW, keys = PW[add], CW[add], keys[add]
        known.update(keys.tolist())
        conn, n_out = self.conn, self.n_out
        for pw, cw, f in zip(PW.tolist(), CW.tolist(), fresh.tolist()):
            lst = conn.get(pw)
            if lst is None:
                conn[pw] = [cw]
            elif f or cw not in lst:
                lst.append(cw)
            else:
                continue
            n_out[pw] += 1


def winner_matrix(winners, n_cells_total: int) -> sp.csr_matrix:
    """Winner sets as the rows of a sparse 0/1 matrix."""
    indptr = np.zeros(len(winners) + 1, dtype=np.int64)
    indptr[1:] = np.cumsum([w.size for w in winners])
    indices = np.concatenate(winners) if winners else np.zeros(0, dtype=np.int64)
    return sp.csr_matrix((np.ones(indices.size), indices, indptr),
                         shape=(len(winners), n_cells_total))


def jaccard(W_db, W_q, n_cells_total: int) -> np.ndarray:
    """|a ∩ b| / |a ∪ b| of every (database, query) pair of winner sets, float32 M x N."""
    A = winner_matrix([np.unique(w) for w in W_db], n_cells_total)
    B = winner_matrix([np.unique(w) for w in W_q], n_cells_total)
    inter = (A @ B.T).toarray()
    union = np.diff(A.indptr)[:, None] + np.diff(B.indptr)[None, :] - inter
    out = np.zeros(inter.shape, dtype=np.float64)
    np.divide(inter, union, out=out, where=union > 0)
    return out.astype(np.float32)


def mcn(X_db, X_q, seed: int = 0, *, n_proj: int = 4096, sparsity: float = 0.25,
        n_cells: int = 32, n_con: int = 200, min_col_activity: float = 0.75,
        n_col_per_pattern: int = 50, k_active: int = 100, p_add_con: float = 0.05,
        device=None, backend: str = "opencl") -> np.ndarray:
    """MCN (SPEC 10; RA-L 2019's parameters as defaults) on descriptors X_db (M x d) and X_q
    (N x d): the Jaccard similarity of the winner cells of each database image and query,
    float32 M x N, higher = better; a deterministic function of ``seed``. A host algorithm:
    ``device`` is unused; ``backend="numpy"`` runs the plain loops of prcl.reference.mcn."""
    check_backend(backend, None)
    seed = check_seed(seed)
    params = check_params(n_proj, sparsity, n_cells, n_con, min_col_activity, n_col_per_pattern,
                          k_active, p_add_con)
    X_db, X_q = check_mcn_descriptors(X_db, X_q)
    if backend == "numpy":
        return reference_mcn(X_db, X_q, seed, params).astype(np.float32)
    rng = np.random.default_rng(seed)
    P = projection_matrix(rng, X_db.shape[1], params.n_proj)
    B_db = slsbh(project(X_db, P), params)
    B_q = slsbh(project(X_q, P), params)
    net = Network(params, rng, B_db.shape[1])
    W_db = [net.step(B_db[t], True) for t in range(B_db.shape[0])]
    net.reset_context()
    W_q = [net.step(B_q[t], False) for t in range(B_q.shape[0])]
    return jaccard(W_db, W_q, net.n_cols * params.n_cells)
