"""ABLE, OPR and VPR (SPEC.md section 10; prcl.baselines.able / opr / vpr).

- ABLE is the Diagonal, on both backends;
- OPR and VPR, fast (heap, node dict, online classes) against the plain float64 reference
  (prcl.reference.graph: list frontier, path walks, looped hash vote) path for path: the path
  after the last query, every arrival answer, the relocalized queries, the score matrix; on
  random, tied (integer), constant-block and zero-block (+inf costs) matrices of awkward sizes;
- hand-traced cases for the search rules, the non-match cost, the lost rule and the hash vote
  (expected paths derived by hand in the comments; both implementations must give them);
- the online forms: s_range = S's range gives the batch result, the running range normalises a
  column at its arrival and never again;
- bad input is an InputError naming the problem.
"""
import math

import numpy as np
import pytest

from prcl import baselines, reference
from prcl.baselines.opr import OPR
from prcl.baselines.vpr import VPR, descriptor_bits
from prcl.errors import InputError
from prcl.reference import graph as refgraph

from conftest import load_dataset

SIZES = [(1, 9), (9, 1), (2, 2), (2, 7), (7, 2), (7, 13), (13, 7), (37, 29), (29, 37), (64, 5)]


def matrices(M, N, seed):
    """Random, tied (integers 0..2), constant blocks and a zero block (+inf costs)."""
    rng = np.random.default_rng(seed)
    out = [rng.random((M, N)), rng.integers(0, 3, (M, N)).astype(np.float64)]
    B = np.full((M, N), 0.6)
    B[: max(1, M // 3)] = 0.3
    B[:, N // 2:] += 0.2
    B[rng.integers(0, M), rng.integers(0, N)] = 1.0
    out.append(B)
    Z = rng.random((M, N)) * 0.5 + 0.5
    Z[: (M + 1) // 2, : (N + 1) // 2] = 0.0                  # +inf costs, whole columns when M is small
    Z[rng.random((M, N)) < 0.15] = 0.0
    out.append(Z)
    return [S for S in out if S.max() > S.min()]


def descriptors(M, N, d, seed):
    rng = np.random.default_rng(seed + 1000)
    X_db = rng.integers(-2, 3, (M, d)).astype(np.float64)
    X_q = rng.integers(-2, 3, (N, d)).astype(np.float64)
    X_q[0] = 1.0                                             # a constant descriptor: no bits
    return X_db, X_q


def run_fast(S, F, e, h, X_db=None, X_q=None, s_range="exact"):
    M, N = S.shape
    rng_ = (S.min(), S.max()) if s_range == "exact" else s_range
    search = OPR(M, F, e, h, s_range=rng_) if X_db is None else VPR(X_db, F, e, h, s_range=rng_)
    for j in range(N):
        if X_db is None:
            search.add(S[:, j])
        else:
            search.add(S[:, j], X_q[j])
    return search


def assert_same_run(search, R):
    rows, match = search.path()
    np.testing.assert_array_equal(rows, R.path_rows)
    np.testing.assert_array_equal(match, R.path_match)
    np.testing.assert_array_equal(search.answers, np.where(R.online_match, R.online_rows, -1))
    np.testing.assert_array_equal(search.result(), R.scores.astype(np.float32))
    if isinstance(search, VPR):
        assert search.lost == R.lost


# --- ABLE ------------------------------------------------------------------------------------

@pytest.mark.parametrize("M,N", [(37, 53), (1, 23), (7, 9), (2, 2)])
def test_able_is_the_diagonal(backend, M, N):
    S = np.random.default_rng(M + N).random((M, N)) * 3 - 1
    for L in (11, 1, 4):
        got = baselines.able(S, L=L, backend=backend)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, baselines.diagonal(S, L=L, backend=backend))
    np.testing.assert_allclose(baselines.able(S, backend=backend), reference.diagonal(S, 11),
                               atol=2e-6)


# --- fast == reference, path for path --------------------------------------------------------

@pytest.mark.parametrize("M,N", SIZES)
@pytest.mark.parametrize("F,e,h", [(5, 0.7, 3.7), (1, 0.7, 3.7), (2, 0.0, 1.5), (3, 1.5, 100.0)])
def test_opr_matches_reference(M, N, F, e, h):
    for k, S in enumerate(matrices(M, N, M * 1000 + N)):
        R = refgraph.graph_search(S, F, e, h)
        assert_same_run(run_fast(S, F, e, h), R)
        got = baselines.opr(S, F=F, e=e, h=h)
        assert got.dtype == np.float32 and got.shape == (M, N)
        np.testing.assert_array_equal(got, R.scores.astype(np.float32))
        np.testing.assert_array_equal(baselines.opr(S, F=F, e=e, h=h, backend="numpy"), got)


@pytest.mark.parametrize("M,N", SIZES)
@pytest.mark.parametrize("F,e,h,d", [(5, 0.7, 3.7, 6), (1, 0.7, 1.5, 3), (2, 0.3, 1.2, 1)])
def test_vpr_matches_reference(M, N, F, e, h, d):
    X_db, X_q = descriptors(M, N, d, M + N)
    relocalized = 0
    for S in matrices(M, N, M * 1000 + N + 1):
        R = refgraph.graph_search(S, F, e, h, X_db=X_db, X_q=X_q)
        search = run_fast(S, F, e, h, X_db, X_q)
        assert_same_run(search, R)
        relocalized += len(R.lost) > 1
        got = baselines.vpr(S, X_db, X_q, F=F, e=e, h=h)
        np.testing.assert_array_equal(got, R.scores.astype(np.float32))
        np.testing.assert_array_equal(baselines.vpr(S, X_db, X_q, F=F, e=e, h=h,
                                                    backend="numpy"), got)
    if N >= 13 and h < 2:
        assert relocalized, "no case relocalized after query 0: the lost rule went untested"


def test_random_runs_match_reference_many_shapes():
    """Many small random problems (ties, zeros, every parameter) at once."""
    rng = np.random.default_rng(19)
    for trial in range(150):
        M, N = int(rng.integers(1, 25)), int(rng.integers(1, 25))
        S = rng.integers(0, 4, (M, N)).astype(np.float64) if trial % 2 else rng.random((M, N))
        S[rng.random((M, N)) < 0.2] = 0.0
        if S.max() == S.min():
            continue
        F, e, h = int(rng.integers(1, 4)), float(rng.choice([0.0, 0.7, 2.0])), float(rng.choice([1.1, 3.7]))
        X_db, X_q = descriptors(M, N, int(rng.integers(1, 7)), trial)
        assert_same_run(run_fast(S, F, e, h), refgraph.graph_search(S, F, e, h))
        assert_same_run(run_fast(S, F, e, h, X_db, X_q),
                        refgraph.graph_search(S, F, e, h, X_db=X_db, X_q=X_q))


def test_gardens_point_runs_match_reference():
    S = load_dataset()["S"][:80, :80]
    R = refgraph.graph_search(S)
    assert_same_run(run_fast(S, 5, 0.7, 3.7), R)
    assert R.path_match.sum() > 40        # a real route: most queries matched


# --- hand-traced cases -----------------------------------------------------------------------

def both(S, F, e, h, X_db=None, X_q=None):
    """The fast run and the reference, checked equal; returns the fast run."""
    search = run_fast(np.asarray(S, dtype=np.float64), F, e, h, X_db, X_q)
    assert_same_run(search, refgraph.graph_search(S, F, e, h, X_db=X_db, X_q=X_q))
    return search


# ŝ = S here (min 0, max 1); columns are queries.
HAND_A = np.array([[0.5, 0.2, 0.5],       # c = 1/ŝ:  2    5   2
                   [1.0, 0.25, 0.2],      #           1    4   5
                   [0.25, 1.0, 0.25],     #           4    1   4
                   [0.0, 0.5, 1.0]])      #          inf   2   1


def test_hand_traced_search():
    """F = 1, e = 0.7, h = 3.7 on HAND_A.
    q0: pop s, push (0,0..3) with acc 2, 1, 4, inf; least c is row 1: best = (0,1); stop (s).
    q1: pop (0,1) (acc 1, best): push (1,0) 6, (1,1) 5, (1,2) 2; least c row 2: best = (1,2)
        (acc 2); stop (x.j = 0).
    q2: frontier (0,0) 2 and (1,2) 2 tie: the lower query first, (0,0): not best, d = 1,
        mean = 2 / 2 = 1, 2 + 1 * 1 * 0.7 = 2.7 < 2 fails: dropped. Pop (1,2) (best): push
        (2,1) 7, (2,2) 6, (2,3) 3; least c row 3: best = (2,3); stop.
    Path rows 1, 2, 3, all c = 1: matches; the arrival answers are the same."""
    s = both(HAND_A, 1, 0.7, 3.7)
    rows, match = s.path()
    assert rows.tolist() == [1, 2, 3] and match.all()
    assert s.answers == [1, 2, 3]
    want = np.zeros((4, 3), dtype=np.float32)
    want[1, 0] = want[2, 1] = want[3, 2] = 1.0
    np.testing.assert_array_equal(s.result(), want)
    np.testing.assert_array_equal(baselines.opr(HAND_A, F=1), want)


HAND_B = HAND_A.copy()
HAND_B[:, 1] = [0.2, 0.25, 0.25, 0.2]      # query 1: c = 5, 4, 4, 5: every node > h = 3.7


def test_hand_traced_non_match_and_visited_child():
    """F = 1, e = 0.7, h = 3.7 on HAND_B.
    q0: as HAND_A: best = (0,1), frontier (0,0) 2, (0,1) 1, (0,2) 4, (0,3) inf.
    q1: pop (0,1): push (1,0) 6, (1,1) 5, (1,2) 5; least c: rows 1, 2 tie at 4, the lower row:
        best = (1,1) (acc 5, c 4 > h: the arrival answer is a non-match, -1).
    q2: pop (0,0) acc 2: d = 1, mean = 5 / 2, 2 + 2.5 * 0.7 = 3.75 < 5: worth; its children
        (1,0), (1,1) are visited; least c (1,1), visited, acc 5 <= 5: best stays (1,1); x.j = 0
        is not 1: go on. Pop (0,2) acc 4: 4 + 1.75 < 5 fails: dropped. Pop (1,1) (acc 5, ties
        (1,2) by the lower row; best): push (2,0) 7, (2,1) 10, (2,2) 9; least c row 0:
        best = (2,0) (c 2); stop.
    Path rows 1, 1, 0; query 1 a non-match: its cell stays 0."""
    s = both(HAND_B, 1, 0.7, 3.7)
    rows, match = s.path()
    assert rows.tolist() == [1, 1, 0] and match.tolist() == [True, False, True]
    assert s.answers == [1, -1, 0]
    want = np.zeros((4, 3), dtype=np.float32)
    want[1, 0], want[0, 2] = 1.0, 0.5
    np.testing.assert_array_equal(s.result(), want)
    # h above every cost on the path: query 1 matches too
    s = both(HAND_B, 1, 0.7, 4.0)
    assert s.path()[1].all() and s.result()[1, 1] == np.float32(0.25)


HAND_V = np.array([[0.5, 0.25, 1.0],      # c:  2   4   1
                   [1.0, 0.5, 0.25],      #     1   2   4
                   [0.5, 0.5, 0.2],       #     2   2   5
                   [0.0, 1.0, 0.5]])      #    inf  1   2
HAND_V_DB = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [1, 1, 0, 0], [0, 0, 1, 1]], dtype=float)
HAND_V_Q = np.array([[1, 1, 0, 0], [0, 1, 0, 0], [0, 1, 0, 0]], dtype=float)


def test_hand_traced_vpr_relocalizes_at_query_0():
    """Bits (x * 255 >= 127 for 0/1 descriptors = x): database 1000, 0100, 1100, 0011;
    n_b = 2, 2, 1, 1, idf = ln 2, ln 2, ln 4, ln 4. Query 0's bits 1100: rows 0, 1, 2 share a
    bit, scores ln 2, ln 2, 2 ln 2; threshold ln 2 + 0.7 ln 2: the only candidate is row 2
    (OPR would start at row 1, the least cost). Node (0,2), acc 2, best.
    q1 (a path of 1 node: not lost): pop (0,2): push (1,1) 4, (1,2) 4, (1,3) 3; least c row 3.
    q2: pop (1,3) (acc 3, best): push (2,2) 8, (2,3) 5; least c row 3. Path 2, 3, 3.
    OPR on the same S: q0 best (0,1); q1 children rows 0..2, c 4, 2, 2: best (1,1) (lower row);
    q2: (0,0), (0,2) (acc 2): 2 + 1 * 1.5 * 0.7 < 3 fails, dropped; (1,1): best (2,0). Path
    1, 1, 0."""
    assert descriptor_bits(HAND_V_DB).astype(int).tolist() == HAND_V_DB.astype(int).tolist()
    s = both(HAND_V, 1, 0.7, 3.7, HAND_V_DB, HAND_V_Q)
    assert s.lost == [0]
    assert s.candidates(HAND_V_Q[0], 0).tolist() == [2]
    assert s.path()[0].tolist() == [2, 3, 3] and s.answers == [2, 3, 3]
    want = np.zeros((4, 3), dtype=np.float32)
    want[2, 0], want[3, 1], want[3, 2] = 0.5, 1.0, 0.5
    np.testing.assert_array_equal(baselines.vpr(HAND_V, HAND_V_DB, HAND_V_Q, F=1), want)
    assert both(HAND_V, 1, 0.7, 3.7).path()[0].tolist() == [1, 1, 0]


HAND_L = np.array([[0.5] * 5 + [0.0, 1.0],      # c: 2 2 2 2 2 inf 1
                   [0.5] * 5 + [0.5, 0.5],      #    2 2 2 2 2  2  2
                   [0.5] * 5 + [1.0, 0.5]])     #    2 2 2 2 2  1  2
HAND_L_DB = np.eye(3)
HAND_L_Q = np.array([[1, 0, 0]] + [[0, 1, 0]] * 4 + [[0, 0, 1], [0, 1, 0]], dtype=float)


def test_hand_traced_vpr_lost_after_five_non_matches():
    """F = 1, e = 0.7, h = 1.5 (c = 2 is a non-match). Bits of eye(3) are the rows; idf ln 3.
    q0 (lost): query bits 100: candidate row 0: (0,0) acc 2.
    q1: pop (0,0): push (1,0) 4, (1,1) 4; c ties: best (1,0). q2: pop (1,0): push (2,0), (2,1)
    acc 6; best (2,0). q3: pop (1,1) acc 4: d = 1, mean 6 / 3 = 2, 4 + 1.4 < 6: worth; push
    (2,2) 6; least c (2,0) (visited, acc 6 <= 6): best stays; pop (2,0) (acc 6, lowest row):
    push (3,0), (3,1) acc 8; best (3,0); stop. q4: pop (2,1): 6 + 1.4 < 8 worth, push (3,2) 8,
    least c (3,0), best stays; pop (2,2): worth, children rows 1, 2 visited, least c (3,1) with
    acc 8 <= 8: best = (3,1); pop (3,0): d = 0, 8 < 8 fails, dropped; pop (3,1) (best): push
    (4,0..2) acc 10; best (4,0); stop.
    q5: the last 5 nodes (4,0), (3,1), (2,0), (1,0), (0,0) all cost 2 > h: lost. Query bits
    001: candidate row 2, a child of (4,0) with acc 10 + 1; best (5,2), a match.
    q6: not lost (c(5,2) = 1): pop (5,2): push (6,1), (6,2); c tie: best (6,1), c 2.
    Path rows 0 0 0 1 0 2 1 (via (3,1) whose parent is (2,0)), only query 5 matches."""
    s = both(HAND_L, 1, 0.7, 1.5, HAND_L_DB, HAND_L_Q)
    assert s.lost == [0, 5]
    rows, match = s.path()
    assert rows.tolist() == [0, 0, 0, 1, 0, 2, 1]
    assert match.tolist() == [False] * 5 + [True, False]
    assert s.answers == [-1] * 5 + [2, -1]
    assert s._node[5 * 3 + 2][0] == 11.0
    want = np.zeros((3, 7), dtype=np.float32)
    want[2, 5] = 1.0
    np.testing.assert_array_equal(baselines.vpr(HAND_L, HAND_L_DB, HAND_L_Q, F=1, h=1.5), want)
    # four non-matches are not lost: with query 4 a match, no relocalization at query 5
    S = HAND_L.copy()
    S[0, 4] = 0.9
    assert both(S, 1, 0.7, 1.5, HAND_L_DB, HAND_L_Q).lost == [0]


HAND_C = np.array([[0.5, 1.0, 1.0],        # c = 1/ŝ:  2   1   1
                   [0.0, 0.25, 0.5],       #          inf  4   2
                   [1.0, 0.25, 0.5],       #           1   4   2
                   [0.0, 0.25, 0.5]])      #          inf  4   2
HAND_C_DB = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 1]], dtype=float)
HAND_C_Q = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 1, 0, 0]], dtype=float)


def test_hand_traced_vpr_relocalization_adds_one_child():
    """SPEC 10: of several candidates only the least-cost one becomes a child. F = 1, h = 3.7.
    Query 0's bits 1000 are rows 0 and 2's: equal scores, both candidates, c = 2 and 1: the
    child is (0,2), acc 1, and (0,0) stays unvisited. q1: pop (0,2): push (1,1..3) acc 5, least
    c (tie) row 1: best (1,1). q2: pop (1,1): push (2,0..2) acc 6, 7, 7: best (2,0). Path
    2, 1, 0 (query 1 a non-match, c 4 > h).
    Had both candidates been pushed (the earlier SPEC): at q2, (0,0) (acc 2; 2 + 1 * 2.5 * 0.7
    < 5) would be expanded, (1,0) (acc 3) become best, then (2,0): path 0, 0, 0."""
    s = both(HAND_C, 1, 0.7, 3.7, HAND_C_DB, HAND_C_Q)
    assert s.lost == [0]
    assert s.candidates(HAND_C_Q[0], 0).tolist() == [0, 2]
    assert 0 not in s._node                        # (0,0): not a child
    rows, match = s.path()
    assert rows.tolist() == [2, 1, 0] and match.tolist() == [True, False, True]
    R = refgraph.graph_search(HAND_C, 1, 0.7, 3.7, X_db=HAND_C_DB, X_q=HAND_C_Q)
    assert R.path_rows.tolist() == [2, 1, 0]


def test_hash_vote_rules():
    """Scores, the 0.7 threshold over sharing images only, the fallbacks."""
    X_db = np.array([[1, 1, 1, 0, 0],      # bits 11100
                     [1, 1, 0, 0, 0],      # 11000
                     [1, 0, 0, 0, 0],      # 10000
                     [0, 0, 0, 0, 1],      # 00001
                     [2, 2, 2, 2, 2]],     # constant: no bits
                    dtype=float)
    s = VPR(X_db)
    n = np.array([3, 2, 1, 0, 1])
    idf = refgraph.idf_weights(n, 5)
    np.testing.assert_allclose(idf, [math.log(5 / 3), math.log(5 / 2), math.log(5), 0, math.log(5)],
                               atol=1e-11)
    # query 11100: rows 0 (all three), 1 (two), 2 (one) share; 3, 4 do not (score 0 ignored)
    # scores ln5/3 + ln5/2 + ln5, ln5/3 + ln5/2, ln5/3: threshold min + 0.7 (max - min)
    sc = [idf[0] + idf[1] + idf[2], idf[0] + idf[1], idf[0]]
    thr = sc[2] + 0.7 * (sc[0] - sc[2])
    want = [r for r in range(3) if sc[r] >= thr]
    assert want == [0]
    assert s.candidates([5, 5, 5, 0, 0], 3).tolist() == want
    assert refgraph.hash_candidates(descriptor_bits(X_db), idf, descriptor_bits([[5, 5, 5, 0, 0]])[0], 3) == want
    # query 00010: bit 3, set in no database image: nobody shares -> the old best's row
    assert s.candidates([0, 0, 0, 1, 0], 3).tolist() == [3]
    # a constant query has no bits -> fallback
    assert s.candidates([7, 7, 7, 7, 7], 1).tolist() == [1]
    # all sharing images score the same: all are candidates (threshold = min)
    assert s.candidates([1, 0, 0, 0, 0], 4).tolist() == [0, 1, 2]


def test_descriptor_bits_floor_rule():
    # (x - min) / (max - min) * 255: 126.99.. -> 126 (no bit), 127 -> bit
    x = np.array([0.0, 127 / 255, 126.999 / 255, 1.0, 0.5])
    assert descriptor_bits(x[None])[0].tolist() == [False, True, False, True, True]
    assert refgraph.descriptor_bits(x[None])[0].tolist() == [False, True, False, True, True]
    assert not descriptor_bits(np.full((2, 4), 3.0)).any()


def test_idf_sums_are_exact_in_any_order():
    rng = np.random.default_rng(3)
    B = rng.random((300, 256)) < 0.4
    w = refgraph.idf_weights(B.sum(axis=0), 300)
    assert np.all(np.abs(w - np.log(300 / np.maximum(B.sum(axis=0), 1))) < 1e-11)
    a = B.astype(np.float64) @ w
    b = np.array([math.fsum(w[B[r]]) for r in range(300)])          # exact sums
    c = np.array([sum(w[B[r]][::-1]) for r in range(300)])          # another order
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(c, b)


# --- online forms ----------------------------------------------------------------------------

def test_online_with_the_batch_range_is_the_batch_run():
    S = load_dataset()["S"][:60, :70]
    lo, hi = float(S.min()), float(S.max())
    s = OPR(60, s_range=(lo, hi))
    answers = [s.add(S[:, j]) for j in range(70)]
    np.testing.assert_array_equal(s.result(), baselines.opr(S))
    R = refgraph.graph_search(S)
    assert answers == np.where(R.online_match, R.online_rows, -1).tolist()
    # the online matrix holds the arrival answers, the batch result the final path
    on = s.online_matrix()
    for j, a in enumerate(answers):
        col = on[:, j]
        if a < 0:
            assert not col.any()
        else:
            assert np.flatnonzero(col).tolist() in ([a], []) and col[a] == np.float32((float(S[a, j]) - lo) / (hi - lo))


def test_online_running_range_normalises_each_column_at_arrival():
    s = OPR(3)
    s.add(np.array([2.0, 2.0, 2.0]))                 # one value seen: ŝ = 1, cost 1 everywhere
    assert s.costs(0, 0, 3) == [1.0, 1.0, 1.0]
    s.add(np.array([0.0, 4.0, 2.0]))                 # range now 0..4
    assert s.s_hat(1, 0, 3) == [0.0, 1.0, 0.5]
    assert s.costs(1, 0, 3) == [math.inf, 1.0, 2.0]
    s.add(np.array([8.0, 4.0, 0.0]))                 # range 0..8; column 1 keeps its costs
    assert s.s_hat(2, 0, 3) == [1.0, 0.5, 0.0]
    assert s.costs(1, 0, 3) == [math.inf, 1.0, 2.0]
    assert s.costs(0, 0, 3) == [1.0, 1.0, 1.0]
    # a column 0 holding S's min and max: the running range is S's range -> the batch run
    S = np.random.default_rng(4).random((9, 12))
    S[0, 0], S[1, 0] = -1.0, 2.0
    s = OPR(9)
    for j in range(12):
        s.add(S[:, j])
    np.testing.assert_array_equal(s.result(), baselines.opr(S))


def test_online_fixed_range_outside_values():
    s = OPR(4, s_range=(0.0, 1.0))
    s.add([-0.5, 2.0, 5e-10, 2e-9])                  # below lo: +inf; above hi: c = 0.5
    assert s.costs(0, 0, 4) == [math.inf, 0.5, math.inf, 1 / 2e-9]      # the 1e-9 floor
    assert refgraph.node_costs([[5e-10, 2e-9, 0.0, 0.5]]).tolist() == [[math.inf, 1 / 2e-9, math.inf, 2.0]]


def test_vpr_online_matches_batch():
    z = load_dataset("nordland357_spring__winter")
    S, X_db, X_q = z["S"][:50, :60], z["D_db"][:50], z["D_q"][:60]
    s = VPR(X_db, s_range=(float(S.min()), float(S.max())))
    for j in range(60):
        s.add(S[:, j], X_q[j])
    np.testing.assert_array_equal(s.result(), baselines.vpr(S, X_db, X_q))


# --- sizes of one ----------------------------------------------------------------------------

def test_one_database_image_or_one_query():
    """M = 1 or N = 1 are valid (no intra-set factor divides by M - 1): one row: the path is
    row 0 at every query; one query: its least-cost row."""
    S = np.array([[0.2, 1.0, 0.5, 0.0]])
    got = baselines.opr(S, h=3.7)
    # ŝ = S (min 0, max 1): c = 5 (> h), 1, 2, inf
    np.testing.assert_array_equal(got, np.array([[0, 1.0, 0.5, 0]], dtype=np.float32))
    S = np.array([[0.1], [0.9], [0.4]])
    np.testing.assert_array_equal(baselines.opr(S), np.array([[0], [1], [0]], dtype=np.float32))
    X = np.ones((3, 2))
    np.testing.assert_array_equal(baselines.vpr(S, X, X[:1]),
                                  np.array([[0], [0], [0]], dtype=np.float32))   # row 0 (fallback)


# --- bad input -------------------------------------------------------------------------------

@pytest.mark.parametrize("fn", ["opr", "vpr"])
def test_bad_inputs(fn):
    S = np.random.default_rng(0).random((6, 5))
    X_db, X_q = np.ones((6, 3)), np.ones((5, 3))
    X_db[:, 0] = 2.0

    def call(S=S, X_db=X_db, X_q=X_q, **kw):
        if fn == "opr":
            return baselines.opr(S, **kw)
        return baselines.vpr(S, X_db, X_q, **kw)

    bad = S.copy()
    bad[2, 3] = np.nan
    with pytest.raises(InputError, match=r"S has 1 non-finite value.*\[2, 3\]"):
        call(bad)
    with pytest.raises(InputError, match="S is constant"):
        call(np.full((6, 5), 0.3))
    with pytest.raises(InputError, match="S must be a 2-D"):
        call(np.ones(5))
    with pytest.raises(InputError, match="F must be >= 1"):
        call(F=0)
    with pytest.raises(InputError, match="F must be an integer"):
        call(F=2.5)
    with pytest.raises(InputError, match="e must be >= 0"):
        call(e=-0.1)
    with pytest.raises(InputError, match="h must be finite"):
        call(h=math.inf)
    with pytest.raises(InputError, match="backend must be one of"):
        call(backend="cuda")
    if fn == "vpr":
        with pytest.raises(InputError, match="X_q has descriptors of width 4 but X_db's are 3"):
            call(X_q=np.ones((5, 4)))
        with pytest.raises(InputError, match=r"X_db must have one row per database image \(6"):
            call(X_db=np.ones((7, 3)))
        with pytest.raises(InputError, match=r"X_q must have one row per query image \(5"):
            call(X_q=np.ones((4, 3)))
        Xn = X_q.copy()
        Xn[1, 1] = np.inf
        with pytest.raises(InputError, match="X_q has 1 non-finite"):
            call(X_q=Xn)


def test_bad_online_inputs():
    s = OPR(4)
    with pytest.raises(InputError, match="must have 4 values, got 3"):
        s.add([1.0, 2.0, 3.0])
    with pytest.raises(InputError, match=r"non-finite.*at \[1\]"):
        s.add([1.0, np.nan, 3.0, 4.0])
    with pytest.raises(InputError, match="1-D vector"):
        s.add(np.ones((4, 1)))
    assert s.n == 0                                  # nothing was taken in
    with pytest.raises(InputError, match="s_range must be finite with lo < hi"):
        OPR(4, s_range=(1.0, 1.0))
    with pytest.raises(InputError, match="M must be >= 1"):
        OPR(0)
    v = VPR(np.eye(4))
    with pytest.raises(InputError, match="descriptor of width d = 4"):
        v.add(np.ones(4), np.ones(3))
    with pytest.raises(InputError, match="finite real"):
        v.add(np.ones(4), [1.0, np.nan, 0.0, 0.0])
