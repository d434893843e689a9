"""The float64 reference of candidate ICM (SPEC.md section 9, prcl/reference/candidates.py):
the candidate rule (ties included), K >= M equal to dense ICM, the frozen nodes' part of every
sum, and the `min` exception, checked by hand on tiny cases."""
import numpy as np
import pytest

import prcl
from prcl import reference
from prcl.errors import InputError
from prcl.params import Params
from prcl.reference.candidates import (DEFAULT_K, CandidateReferenceStepper, candidate_mask,
                                       lists_mask, masked_step, resolve_candidates, top_k_rows)

from conftest import random_problem


def brute_top(v, K):
    """The K rows of largest v, ties to the lower row, by Python's sort on (-value, row)."""
    return set(sorted(range(len(v)), key=lambda r: (-v[r], r))[:K])


# --- the candidate rule ----------------------------------------------------------------------

@pytest.mark.parametrize("causal", [False, True])
@pytest.mark.parametrize("M,N,K", [(37, 53, 3), (7, 9, 1), (20, 15, 6), (5, 4, 4)])
def test_rule_is_top_k_of_shat_and_seqconv(M, N, K, causal):
    S, _, _ = random_problem(M, N, seed=M + K)
    S_hat = reference.normalize(S)
    SC = reference.seqconv(S_hat, 11, causal)
    mask = candidate_mask(S_hat, K, 11, causal)
    for j in range(N):
        want = brute_top(S_hat[:, j], K) | brute_top(SC[:, j], K)
        assert set(np.flatnonzero(mask[:, j])) == want
        assert K <= mask[:, j].sum() <= 2 * K


def test_rule_ties_go_to_the_lower_row():
    S_hat = np.array([[0.5, 0.2], [0.9, 0.2], [0.9, 0.2], [0.1, 0.2]])
    rows = top_k_rows(S_hat, 1)
    assert rows[0].tolist() == [1, 0]                 # 0.9 twice: row 1; a constant column: row 0
    rows = top_k_rows(S_hat, 3)
    assert sorted(rows[:, 0].tolist()) == [0, 1, 2] and sorted(rows[:, 1].tolist()) == [0, 1, 2]


def test_rule_with_tied_rows_everywhere():
    """Whole duplicated rows: S_hat and SeqConv tie between the copies; the lower one wins."""
    rng = np.random.default_rng(4)
    base = rng.random((6, 12))
    S_hat = reference.normalize(np.vstack([base, base]))       # row r and r + 6 are equal
    SC = reference.seqconv(S_hat)
    mask = candidate_mask(S_hat, 2)
    for j in range(12):
        want = brute_top(S_hat[:, j], 2) | brute_top(SC[:, j], 2)
        assert set(np.flatnonzero(mask[:, j])) == want


def test_seqconv_part_adds_rows_that_shat_alone_misses():
    """A diagonal sequence of moderate values beats an isolated maximum under SeqConv."""
    M = N = 15
    S = np.full((M, N), 0.1)
    S[np.arange(N), np.arange(N)] = 0.6          # the sequence
    S[0, 7] = 1.0                                # an isolated peak in column 7
    S_hat = reference.normalize(S)
    mask = candidate_mask(S_hat, 1)
    assert mask[0, 7] and mask[7, 7] and mask[:, 7].sum() == 2


def test_k_at_least_m_takes_every_node():
    S, _, _ = random_problem(6, 5, seed=2)
    assert candidate_mask(reference.normalize(S), 6).all()
    assert candidate_mask(reference.normalize(S), 9).all()


# --- the candidates argument -----------------------------------------------------------------

def test_resolve_candidates():
    assert resolve_candidates(True, 10, 4) == ("k", DEFAULT_K)
    assert resolve_candidates(3, 10, 4) == ("k", 3)
    assert resolve_candidates(np.int64(12), 10, 4) == ("k", 12)      # K > M: every node
    kind, lists = resolve_candidates([[0, 3], [-1, -1], [9, 2], [1, -1]], 10, 4)
    assert kind == "lists" and lists.shape == (4, 2)
    mask = lists_mask(lists, 10)
    assert mask.sum() == 5 and mask[9, 2] and not mask[:, 1].any()


@pytest.mark.parametrize("bad,match", [
    (0, "K >= 1"), (-2, "K >= 1"), (False, "count K"), (2.5, "count K"), ("5", "count K"),
    ([[0, 10], [1, 2], [0, 1]], "out of range"), ([[0, -2], [1, 2], [0, 1]], "out of range"),
    ([[3, 3], [1, 2], [0, 1]], "twice"), ([[0, 1], [1, 2]], "N x K'"),
    ([0, 1, 2], "N x K'"), ([[0.0, 1.0], [1, 2], [0, 1]], "integer"),
])
def test_bad_candidates_are_input_errors(bad, match):
    with pytest.raises(InputError, match=match):
        resolve_candidates(bad, 10, 3)


@pytest.mark.parametrize("bad", [0, [[0, 1]] * 3, [[0, 99]] * 5])
def test_entry_points_reject_bad_candidates(bad):
    S, S_db, S_q = random_problem(8, 5, seed=1)
    with pytest.raises(InputError):
        prcl.optimize(S, S_db, S_q, backend="numpy", candidates=bad)


# --- K >= M is dense ICM ---------------------------------------------------------------------

@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("mode", [dict(seq=True), dict(seq=False), dict(causal=True),
                                  dict(enhance="contrast"), dict(seq_target="mean")])
@pytest.mark.parametrize("extra", [0, 3])
def test_k_at_least_m_equals_dense_reference(method, mode, extra):
    M, N = 13, 17
    S, S_db, S_q = random_problem(M, N, seed=5)
    kw = dict(method=method, max_iter=30, **mode)
    dense = prcl.optimize(S, S_db, S_q, backend="numpy", **kw)
    cand = prcl.optimize(S, S_db, S_q, backend="numpy", candidates=M + extra, **kw)
    assert isinstance(cand, prcl.SparseResult) and cand.nnz == M * N
    assert (cand.iterations, cand.converged, cand.w_seq, cand.backoffs) == \
        (dense.iterations, dense.converged, dense.w_seq, dense.backoffs)
    np.testing.assert_array_equal(cand.to_dense(), dense.S)


def test_k_at_least_m_with_one_side_and_accelerate():
    S, S_db, _ = random_problem(9, 11, seed=8, q=False)
    kw = dict(method="mul", accelerate=True, max_iter=60)
    dense = prcl.optimize(S, S_db, None, backend="numpy", **kw)
    cand = prcl.optimize(S, S_db, None, backend="numpy", candidates=9, **kw)
    assert cand.iterations == dense.iterations
    np.testing.assert_array_equal(cand.to_dense(), dense.S)


# --- the frozen nodes ------------------------------------------------------------------------

@pytest.mark.parametrize("seq", [True, False])
def test_mul_step_is_the_dense_step_on_the_masked_iterate(seq):
    """`mul` has no exception: the candidates' update is SPEC 2's on the full iterate whose
    frozen nodes hold S_hat (they enter every sum and line), nothing else."""
    M, N = 12, 14
    S, S_db, S_q = random_problem(M, N, seed=3)
    S_hat, D, Q = (reference.normalize(X) for X in (S, S_db, S_q))
    mask = candidate_mask(S_hat, 2)
    rng = np.random.default_rng(0)
    P = np.where(mask, rng.random((M, N)), S_hat)
    p = Params(method="mul", seq=seq)
    got = masked_step(P, S_hat, mask, D, Q, p)
    dense = reference.icm_step(P, S_hat, D, Q, p)
    np.testing.assert_array_equal(got[mask], dense[mask])
    np.testing.assert_array_equal(got[~mask], S_hat[~mask])


def test_frozen_nodes_enter_the_loop_sum_by_hand():
    """3 x 1, loop DB only: node 0 is the only candidate; its update uses the frozen nodes 1, 2
    at S_hat with the dense divisor M - 1 = 2."""
    S_hat = np.array([[0.2], [0.8], [0.5]])
    D = np.array([[1.0, 0.5, 0.25], [0.5, 1.0, 0.0], [0.25, 0.0, 1.0]])
    mask = np.array([[True], [False], [False]])
    p = Params(method="mul", seq=False, w_excl_db=0.0, w_loop_db=1.0)
    P = S_hat.copy()
    P[0, 0] = 0.4                                   # the candidate's current value
    got = masked_step(P, S_hat, mask, D, None, p)
    c = 1.0 / 2
    a = 1 + c * (0.5 + 0.25)
    b = -2 * 0.2 - 2 * c * (0.5 * 0.8 + 0.25 * 0.5)  # frozen p = S_hat
    assert got[0, 0] == pytest.approx(-b / (2 * a), abs=1e-15)
    assert got[1, 0] == 0.8 and got[2, 0] == 0.5


def test_frozen_nodes_enter_the_mul_exclusion_by_hand():
    S_hat = np.array([[0.2], [0.8], [0.5]])
    D = np.array([[1.0, 0.5, 0.25], [0.5, 1.0, 0.0], [0.25, 0.0, 1.0]])
    mask = np.array([[True], [False], [True]])
    p = Params(method="mul", seq=False, w_loop_db=0.0, w_excl_db=2.0)
    P = np.array([[0.3], [0.8], [0.6]])
    got = masked_step(P, S_hat, mask, D, None, p)
    e = 2.0 / 2
    a0 = 1 + e * ((1 - 0.5) * 0.8 ** 2 + (1 - 0.25) * 0.6 ** 2)
    a2 = 1 + e * ((1 - 0.25) * 0.3 ** 2 + (1 - 0.0) * 0.8 ** 2)
    assert got[0, 0] == pytest.approx(0.2 / a0, abs=1e-15)
    assert got[2, 0] == pytest.approx(0.5 / a2, abs=1e-15)


def test_frozen_nodes_enter_the_lines():
    """seq only: a candidate's line passes frozen nodes, which count with S_hat."""
    M, N = 9, 9
    rng = np.random.default_rng(1)
    S_hat = rng.random((M, N))
    mask = np.zeros((M, N), dtype=bool)
    mask[4, 4] = True
    P = S_hat.copy()
    P[4, 4] = 0.0
    p = Params(method="mul", seq=True, w_seq=0.5)
    got = masked_step(P, S_hat, mask, None, None, p)
    target = reference.seq_sum(P)[4, 4]
    assert got[4, 4] == pytest.approx((S_hat[4, 4] + 0.5 * target) / 1.5, abs=1e-14)


def test_min_exception_by_hand():
    """`min`, 4 x 1 column, candidates 0 and 2: node 0 (p = 0.3) is below frozen node 1 (0.9)
    and candidate 2 (0.6); only the candidate counts (frozen nodes are less similar than every
    candidate). Node 2 (0.6) is below frozen node 1 only: nothing."""
    S_hat = np.array([[0.3], [0.9], [0.6], [0.1]])
    D = np.array([[1.0, 0.5, 0.25, 0.0], [0.5, 1.0, 0.0, 0.0],
                  [0.25, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    mask = np.array([[True], [False], [True], [False]])
    p = Params(method="min", seq=False, w_loop_db=0.0, w_excl_db=3.0)
    got = masked_step(S_hat, S_hat, mask, D, None, p)
    e = 3.0 / 3
    assert got[0, 0] == pytest.approx(0.3 / (1 + e * (1 - 0.25)), abs=1e-15)
    assert got[2, 0] == pytest.approx(0.6, abs=1e-15)
    # the dense update counts the frozen node 1 too
    dense = reference.icm_step(S_hat, S_hat, D, None, p)
    assert dense[0, 0] == pytest.approx(0.3 / (1 + e * ((1 - 0.5) + (1 - 0.25))), abs=1e-15)


def test_min_exception_along_rows_and_ties_add_nothing():
    """The query side: row 0 with candidates (0, 0), (0, 2); (0, 1) frozen above both; a tie
    between the two candidates adds nothing."""
    S_hat = np.array([[0.4, 0.9, 0.4], [0.1, 0.2, 0.3]])
    Q = np.array([[1.0, 0.5, 0.2], [0.5, 1.0, 0.1], [0.2, 0.1, 1.0]])
    mask = np.array([[True, False, True], [False, False, False]])
    p = Params(method="min", seq=False, w_loop_q=0.0, w_excl_q=2.0)
    got = masked_step(S_hat, S_hat, mask, None, Q, p)
    np.testing.assert_allclose(got, S_hat, atol=1e-15)           # ties and frozen: nothing
    P = S_hat.copy()
    P[0, 2] = 0.5                                                 # now (0, 0) < (0, 2)
    got = masked_step(P, S_hat, mask, None, Q, p)
    assert got[0, 0] == pytest.approx(0.4 / (1 + 1.0 * (1 - 0.2)), abs=1e-15)
    assert got[0, 2] == pytest.approx(0.4, abs=1e-15)


def test_delta_is_over_the_candidates():
    S, S_db, S_q = random_problem(10, 12, seed=6)
    S_hat, D, Q = (reference.normalize(X) for X in (S, S_db, S_q))
    mask = candidate_mask(S_hat, 2)
    st = CandidateReferenceStepper(S_hat, D, Q, mask, Params())
    st.reset()
    delta = st.step(0.5)
    assert delta == pytest.approx(np.abs(st.S - S_hat)[mask].max(), abs=0)
    np.testing.assert_array_equal(st.S[~mask], S_hat[~mask])


def test_caller_lists_equal_the_rule_as_lists():
    """Lists equal to the rule's candidates give the same result as candidates=K."""
    M, N, K = 14, 11, 2
    S, S_db, S_q = random_problem(M, N, seed=9)
    mask = candidate_mask(reference.normalize(S), K)
    width = mask.sum(axis=0).max()
    lists = np.full((N, width), -1)
    for j in range(N):
        r = np.flatnonzero(mask[:, j])[::-1]           # any order
        lists[j, :r.size] = r
    a = prcl.optimize(S, S_db, S_q, backend="numpy", candidates=K, max_iter=10)
    b = prcl.optimize(S, S_db, S_q, backend="numpy", candidates=lists, max_iter=10)
    assert b.K is None and a.K == K
    np.testing.assert_array_equal(a.indptr, b.indptr)
    np.testing.assert_array_equal(a.rows, b.rows)
    np.testing.assert_array_equal(a.values, b.values)


def test_empty_lists_give_no_variables():
    S, S_db, S_q = random_problem(6, 4, seed=2)
    r = prcl.optimize(S, S_db, S_q, backend="numpy", candidates=np.full((4, 2), -1))
    assert r.nnz == 0 and r.converged and r.iterations == 1
