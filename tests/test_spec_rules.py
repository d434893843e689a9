"""One test per SPEC.md rule, each run on both backends where the rule is observable.

Expected values are derived by hand from the rule, not from either implementation.
"""
import numpy as np
import pytest

import prcl
from prcl import reference
from prcl.errors import InputError
from prcl.params import backoff
from prcl.seqlines import line_offsets, round_half_away

from conftest import random_problem, sym

def one_step(S, S_db=None, S_q=None, backend="numpy", **kw):
    kw.setdefault("seq", False)
    return prcl.optimize(S, S_db, S_q, max_iter=1, tol=0, backend=backend, **kw, preset="paper").S.astype(np.float64)


# --- SPEC 1: normalisation ------------------------------------------------------------------

def test_normalize_is_global_min_max_with_diagonal():
    X = np.array([[5.0, 1.0, 2.0], [1.0, 5.0, 3.0], [2.0, 3.0, 5.0]])
    got = reference.normalize(X)
    # the maximum 5 sits on the diagonal and still defines the scale
    np.testing.assert_allclose(got, (X - 1.0) / 4.0)


def test_optimize_normalises_all_three_inputs(backend):
    S, S_db, S_q = random_problem(17, 19, seed=5)
    S, S_db, S_q = 3.0 * S - 1.0, 10.0 * S_db + 4.0, 0.5 * S_q - 7.0
    np.fill_diagonal(S_db, 100.0)          # diagonal maximum: must enter the min-max
    a = prcl.optimize(S, S_db, S_q, max_iter=3, tol=0, backend=backend, preset="paper")
    n = lambda X: (X - X.min()) / (X.max() - X.min())
    b = prcl.optimize(n(S), n(S_db), n(S_q), max_iter=3, tol=0, normalize=False, backend=backend, preset="paper")
    np.testing.assert_allclose(a.S, b.S, atol=2e-6)


@pytest.mark.parametrize("which", ["S", "S_db", "S_q"])
def test_constant_matrix_is_an_error(backend, which):
    S, S_db, S_q = random_problem(6, 7, seed=1)
    args = {"S": S, "S_db": S_db, "S_q": S_q}
    args[which] = np.full_like(args[which], 0.25)
    with pytest.raises(InputError, match=rf"{which} is constant"):
        prcl.optimize(args["S"], args["S_db"], args["S_q"], backend=backend, preset="paper")


def test_constant_matrix_is_fine_without_normalisation(backend):
    S = np.full((5, 6), 0.5)
    r = prcl.optimize(S, seq=False, normalize=False, backend=backend, preset="paper")
    np.testing.assert_allclose(r.S, 0.5)


# --- SPEC 2: the update -----------------------------------------------------------------------

def test_prior_only_keeps_s_hat(backend):
    S, _, _ = random_problem(9, 11, seed=2, db=False, q=False)
    got = one_step(S, backend=backend)
    np.testing.assert_allclose(got, reference.normalize(S), atol=1e-6)


def test_hand_computed_two_by_two(backend):
    """Eq. (19) of the paper (mul, DB side only) on a 2 x 2 example computed by hand."""
    S = np.array([[0.8, 0.2], [0.4, 0.6]])
    D = np.array([[1.0, 0.5], [0.5, 1.0]])
    # M = 2: sums over k != i have one term, 1/(M-1) = 1; w_loop = 1, w_excl = 20
    # s_ij = (s_ij + D_ik s_kj) / (1 + D_ik + 20 (1 - D_ik) s_kj^2),  k = 1 - i
    want = np.empty((2, 2))
    for i in range(2):
        k = 1 - i
        for j in range(2):
            want[i, j] = (S[i, j] + 0.5 * S[k, j]) / (1 + 0.5 + 20 * 0.5 * S[k, j] ** 2)
    got = one_step(S, D, normalize=False, backend=backend)
    np.testing.assert_allclose(got, want, atol=1e-6)


@pytest.mark.parametrize("method", ["mul", "min"])
def test_diagonal_of_intra_sets_is_excluded(backend, method):
    S, S_db, S_q = random_problem(13, 10, seed=4)
    a = one_step(S, S_db, S_q, method=method, normalize=False, backend=backend)
    S_db2, S_q2 = S_db.copy(), S_q.copy()
    np.fill_diagonal(S_db2, 0.0)           # any diagonal: it must not matter
    np.fill_diagonal(S_q2, 0.37)
    b = one_step(S, S_db2, S_q2, method=method, normalize=False, backend=backend)
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_asymmetric_q_uses_rows(backend):
    """Q side: sum_l Q_jl p_il, with j the row of S_q (matters only when S_q is asymmetric)."""
    rng = np.random.default_rng(8)
    S = rng.random((3, 4))
    Q = rng.random((4, 4))
    got = one_step(S, None, Q, normalize=False, backend=backend)
    want = np.empty((3, 4))
    for i in range(3):
        for j in range(4):
            ls = [l for l in range(4) if l != j]
            num = S[i, j] + sum(Q[j, l] * S[i, l] for l in ls) / 3
            den = 1 + sum(Q[j, l] for l in ls) / 3 + 20 / 3 * sum((1 - Q[j, l]) * S[i, l] ** 2 for l in ls)
            want[i, j] = num / den
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_min_ties_add_nothing(backend):
    """Every column constant: every DB comparison p_ij < p_kj is a tie, so excl_DB adds nothing."""
    M, N = 6, 5
    S = np.tile(np.linspace(0.2, 0.9, N), (M, 1))     # column j constant
    D = sym(np.random.default_rng(0).random((M, M)))
    got = one_step(S, D, method="min", normalize=False, w_loop_db=1.0, backend=backend)
    D0 = D - np.diag(np.diag(D))
    c = 1.0 / (M - 1)
    want = (S + c * D0 @ S) / (1 + c * D0.sum(1)[:, None])      # prior + loop only
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_min_strict_comparison_decided_by_previous_iterate(backend):
    """Node (0,0) is below (1,0) and (2,0) in column 0; they are above it: only (0,0) pays."""
    S = np.array([[0.1, 0.5], [0.7, 0.5], [0.7, 0.5]])
    D = np.full((3, 3), 0.25)
    np.fill_diagonal(D, 1.0)
    got = one_step(S, D, method="min", normalize=False, w_loop_db=0.0, w_excl_db=2.0, backend=backend)
    # node (0,0): two k with p_kj > 0.1, each (1 - 0.25): a = 1 + 2/2 * 1.5 = 2.5
    assert got[0, 0] == pytest.approx(0.1 / 2.5, abs=1e-7)
    # nodes (1,0), (2,0): tie with each other (nothing), above (0,0) (nothing): a = 1
    assert got[1, 0] == pytest.approx(0.7, abs=1e-7)
    assert got[2, 0] == pytest.approx(0.7, abs=1e-7)
    # column 1 all tied: unchanged
    np.testing.assert_allclose(got[:, 1], 0.5, atol=1e-7)


# --- SPEC 3: SeqConv geometry -------------------------------------------------------------------

def test_offsets_are_rounded_half_away_from_zero_exactly():
    dcol, drow = line_offsets(11)
    assert list(dcol) == list(range(-5, 6))
    slope = {8: 0, 9: 1, 10: 2, 11: 3, 12: 4}
    o = lambda p, d: drow[slope[p], d + 5]
    assert o(9, 5) == 5 and o(9, -5) == -5          # 4.5 -> 5, -4.5 -> -5 (float32: 4)
    assert o(11, 5) == 6 and o(11, -5) == -6        # 5.5 -> 6
    assert o(8, 3) == 2 and o(8, -3) == -2          # 2.4 -> 2
    assert o(12, 4) == 5 and o(9, 3) == 3           # 4.8 -> 5, 2.7 -> 3
    assert all(o(10, d) == d for d in range(-5, 6))
    assert round_half_away(-15, 10) == -2 and round_half_away(25, 10) == 3


def test_causal_offsets():
    dcol, drow = line_offsets(11, causal=True)
    assert list(dcol) == list(range(-10, 1))
    assert drow[1, 5] == round_half_away(9 * -5, 10) == -5


@pytest.mark.parametrize("p", [8, 9, 10, 11, 12])
def test_seq_line_of_each_slope_is_found_whole(backend, p):
    """A line of ones drawn with slope p/10 through (20, 20): its sum must be exactly L = 11."""
    P = np.zeros((41, 41))
    for d in range(-5, 6):
        P[20 + round_half_away(p * d, 10), 20 + d] = 1.0
    got = prcl.seqconv(P, backend=backend, target="sum")
    assert got[20, 20] == pytest.approx(11.0)
    assert prcl.seqconv(P, backend=backend)[20, 20] == pytest.approx(1.0)


def test_border_truncation(backend):
    """On a matrix of ones, the line sum counts only the in-range samples."""
    M, N = 30, 40
    P = np.ones((M, N))
    s = prcl.seqconv(P, backend=backend, target="sum")
    assert s[15, 20] == 11                 # interior: all L samples
    assert s[0, 0] == 6                    # d = 0..5 in range (o >= 0 for d >= 0)
    assert s[0, N - 1] == 1                # d <= 0 -> rows i + o < 0 except d = 0
    assert s[15, 0] == 6 and s[15, N - 1] == 6
    assert s[M - 1, N - 1] == 6
    # row 2, slope 0.8: o(d) for d = -5..-1 is -4, -3, -2, -2, -1 (-3.2 -> -3, -2.4 -> -2,
    # -1.6 -> -2): rows 2 + o >= 0 for d >= -3, so 3 + 6 = 9 samples; slopes >= 0.9 keep 8.
    assert s[2, 20] == 9
    np.testing.assert_allclose(prcl.seqconv(P, backend=backend), 1.0)   # the mean is 1 everywhere


def test_causal_border(backend):
    P = np.ones((30, 40))
    s = prcl.seqconv(P, backend=backend, target="sum", causal=True)
    assert s[15, 0] == 1                   # only d = 0
    assert s[15, 39] == 11
    assert s[25, 5] == 6                   # d = -5..0 in range


def test_seq_factor_uses_sum_or_mean(backend):
    S, _, _ = random_problem(25, 27, seed=9, db=False, q=False)
    S_hat = reference.normalize(S)
    w = 0.2
    for target, f in (("sum", reference.seq_sum), ("mean", reference.seqconv)):
        got = one_step(S, seq=True, w_seq=w, seq_target=target, backend=backend)
        want = (S_hat + w * f(S_hat)) / (1 + w)
        np.testing.assert_allclose(got, want, atol=2e-6)


# --- SPEC 4: the host loop ---------------------------------------------------------------------

def test_backoff_arithmetic():
    w, seen = 0.5, []
    for _ in range(6):
        w = backoff(w)
        seen.append(w)
    assert seen == [0.4, 0.3, 0.2, 0.1, 0.0, 0.0]


def _diverging(M=30, N=30):
    # normalize=False inputs in [0, 1], no intra-set factors: s = (s_hat + w SeqSum) / (1 + w),
    # SeqSum ~ L * p, so the iterate grows by ~ L w / (1 + w) per iteration while that exceeds 1.
    return np.random.default_rng(1).uniform(0.5, 1.0, (M, N))


def test_backoff_resets_and_restarts_budget(backend):
    trace = []
    S = _diverging()
    r = prcl.optimize(S, seq=True, w_seq=0.5, normalize=False, max_iter=40, backend=backend,
                      progress=lambda it, d, w: trace.append((it, d, w)), preset="paper")
    ws = [w for _, _, w in trace]
    # w drops by exactly 0.1 per backoff, never otherwise
    steps = [round(a - b, 9) for a, b in zip(ws, ws[1:]) if a != b]
    assert steps and all(s == 0.1 for s in steps)
    assert r.backoffs == len(steps) and r.w_seq == ws[-1] == round(0.5 - 0.1 * r.backoffs, 9)
    # each backoff happens on an iteration whose delta exceeds 2
    for (it, d, w), (_, _, w2) in zip(trace, trace[1:]):
        if w2 != w:
            assert d > 2
    # the iterate resets: the final attempt equals a fresh run with the final w
    fresh = prcl.optimize(S, seq=True, w_seq=r.w_seq, normalize=False, max_iter=40, backend=backend, preset="paper")
    assert fresh.backoffs == 0
    np.testing.assert_array_equal(fresh.S, r.S)
    last_attempt = sum(1 for _, _, w in trace if w == r.w_seq)
    assert last_attempt == fresh.iterations
    assert r.iterations == len(trace)


def test_budget_restarts_after_backoff(backend):
    """With max_iter smaller than the total, the final attempt still gets a full budget."""
    S = _diverging()
    trace = []
    r = prcl.optimize(S, seq=True, w_seq=0.5, normalize=False, max_iter=6, tol=0, backend=backend,
                      progress=lambda it, d, w: trace.append(w), preset="paper")
    assert r.backoffs >= 2
    assert trace.count(r.w_seq) == 6            # full budget after the last reset
    assert r.iterations == len(trace) > 6 and not r.converged


def test_five_backoffs_reach_exactly_zero(backend):
    S = _diverging()
    # L = 31: the growth factor 31 w / (1 + w) exceeds 1 for every w >= 0.1
    r = prcl.optimize(S, seq=True, w_seq=0.5, L=31, normalize=False, max_iter=50, backend=backend, preset="paper")
    assert r.backoffs == 5 and r.w_seq == 0.0
    # with w = 0 the prior alone remains: S = S_hat after convergence
    np.testing.assert_allclose(r.S, S, atol=1e-6)
    assert r.converged


def test_convergence_stops_below_tol(backend):
    S, S_db, S_q = random_problem(20, 24, seed=6)
    trace = []
    r = prcl.optimize(S, S_db, S_q, tol=1e-3, backend=backend,
                      progress=lambda it, d, w: trace.append(d), preset="paper")
    assert r.converged and r.iterations == len(trace) < 200
    assert trace[-1] < 1e-3 and all(d >= 1e-3 for d in trace[:-1])
    assert r.delta == trace[-1]


def test_max_iter_caps_the_run(backend):
    S, S_db, S_q = random_problem(20, 24, seed=6)
    r = prcl.optimize(S, S_db, S_q, max_iter=4, tol=0, backend=backend, preset="paper")
    assert r.iterations == 4 and not r.converged


def test_seq_off_reports_zero_weight(backend):
    S, S_db, S_q = random_problem(8, 9, seed=6)
    r = prcl.optimize(S, S_db, S_q, seq=False, backend=backend, preset="paper")
    assert r.w_seq == 0.0 and r.backoffs == 0


def test_defaults_are_the_papers():
    from prcl.params import make_params
    for method, w in (("mul", 0.5), ("min", 0.2)):
        p = make_params(method=method)
        assert (p.w_seq, p.w_loop_db, p.w_loop_q, p.w_excl_db, p.w_excl_q) == (w, 1, 1, 20, 20)
        assert (p.max_iter, p.tol, p.L) == (200, 1e-4, 11)


# --- on_stall="backoff" (issue 12): a budget that runs out unconverged backs off like a divergence

def test_on_stall_backoff_restarts_with_lower_weight(backend):
    S, S_db, S_q = random_problem(20, 24, seed=6)
    trace = []
    # tol = 0 never converges: every budget stalls; w_seq 0.3 -> 0.2 -> 0.1, and there it stops
    # (a stall never backs off to 0, which would drop the sequence factor)
    r = prcl.optimize(S, S_db, S_q, method="min", w_seq=0.3, max_iter=5, tol=0, on_stall="backoff",
                      backend=backend, progress=lambda it, d, w: trace.append(w), preset="paper")
    assert trace == [0.3] * 5 + [0.2] * 5 + [0.1] * 5
    assert r.backoffs == 2 and r.w_seq == 0.1 and r.iterations == 15 and not r.converged
    # the last attempt starts from S_hat: it equals a fresh run with the final weight
    fresh = prcl.optimize(S, S_db, S_q, method="min", w_seq=0.1, max_iter=5, tol=0, backend=backend, preset="paper")
    np.testing.assert_array_equal(fresh.S, r.S)


def test_on_stall_backoff_never_drops_the_sequence_factor(backend):
    S, S_db, S_q = random_problem(20, 24, seed=6)
    r = prcl.optimize(S, S_db, S_q, method="min", w_seq=0.1, max_iter=4, tol=0, on_stall="backoff",
                      backend=backend, preset="paper")
    assert r.iterations == 4 and r.backoffs == 0 and r.w_seq == 0.1


def test_on_stall_backoff_leaves_converged_runs_alone(backend):
    S, S_db, S_q = random_problem(20, 24, seed=6)
    a = prcl.optimize(S, S_db, S_q, tol=1e-3, backend=backend, preset="paper")
    b = prcl.optimize(S, S_db, S_q, tol=1e-3, on_stall="backoff", backend=backend, preset="paper")
    assert a.converged and b.converged and a.iterations == b.iterations and b.backoffs == a.backoffs
    np.testing.assert_array_equal(a.S, b.S)


def test_on_stall_default_is_spec(backend):
    S, S_db, S_q = random_problem(20, 24, seed=6)
    r = prcl.optimize(S, S_db, S_q, max_iter=4, tol=0, backend=backend, preset="paper")
    assert r.iterations == 4 and r.backoffs == 0 and r.params["on_stall"] == "stop"
