"""Issue 21: the online answer as good as batch from the first query. The two rules of the
protocol that do it (prcl.params.Plan): the stream's first columns' sequence lines shifted
forward so that they keep L samples (``start_lines="shift"``, prcl.reference.online.start_shift),
and each answer divided by its largest value (``calibrate="max"``); both against the float64
reference and one by one, and the result pinned on the packaged data (online AP at lag 5
against batch ICM, whole streams and their first 100 queries)."""
import numpy as np
import pytest

import prcl
from prcl import metrics, reference
from prcl.errors import InputError
from prcl.online import online_replay
from prcl.params import make_params, make_plan
from prcl.reference.online import (calibrate_answer, online_line_offsets, shifted_line_offsets,
                                   start_shift)

from conftest import load_dataset, random_problem


# ------------------------------------------------------------------------------ start_lines


@pytest.mark.parametrize("L,causal,lag,want", [
    # trailing lines, lag 5: columns 0..5 shift 5 (capped at lag), then 4, 3, 2, 1, 0
    (11, True, 5, [5, 5, 5, 5, 5, 5, 4, 3, 2, 1, 0, 0, 0]),
    # lag 10: still at most L // 2 = 5 ahead (as far as a centred line reaches)
    (11, True, 10, [5, 5, 5, 5, 5, 5, 4, 3, 2, 1, 0, 0]),
    (11, True, 3, [3, 3, 3, 3, 3, 3, 3, 3, 2, 1, 0, 0]),
    (11, True, 0, [0] * 12),                       # lag 0: nothing ahead has arrived
    (11, False, 5, [0] * 12),                      # centred lines reach L // 2 ahead already
    (11, False, 7, [0] * 8),
    (11, False, 2, [0] * 10),                      # centred g = lag = 2: the cap is lag
    (5, True, 2, [2, 2, 2, 1, 0, 0]),
])
def test_start_shift_rule(L, causal, lag, want):
    got = [start_shift(a, L, causal, lag) for a in range(len(want))]
    assert got == want
    assert all(start_shift(a, L, causal, lag, "truncate") == 0 for a in range(len(want)))
    dcol, _ = online_line_offsets(L, causal, lag)
    for a, sh in enumerate(got):
        d = dcol + sh
        assert d.max() <= max(min(lag, L // 2), int(dcol[-1]))   # never beyond the answer's arrival
        if sh:                                      # L samples where the stream allows
            assert (a + d >= 0).sum() == min(L, a + d.max() + 1)


def test_shifted_rows_are_spec3s():
    """The row offsets of a shifted line are SPEC 3's round_half_away(slope * d), per d."""
    dcol, drow = online_line_offsets(11, True, 5)
    d2, drow2 = shifted_line_offsets(dcol, 0)
    assert np.array_equal(d2, dcol) and np.array_equal(drow2, drow)
    d5, drow5 = shifted_line_offsets(dcol, 5)
    assert list(d5) == list(range(-5, 6))
    full, drowf = online_line_offsets(11, False, 5)     # offsets -5..5: the centred lines
    assert np.array_equal(d5, full) and np.array_equal(drow5, drowf)


def test_reference_uses_the_shift_at_the_stream_start():
    """OnlineReference._lines: window column j of n at query t has absolute index t - n + 1 + j."""
    S, S_db, S_q = random_problem(13, 30, seed=5)
    params, plan = prcl.params.online_run(None, None, {"method": "mul", "lag": 5})
    on = reference.OnlineReference(reference.normalize(S_db), params, plan)
    dcol, _ = online_line_offsets(params.L, True, 5)
    for t in range(30):
        on.add(S[:, t], S_q[t, max(0, t - plan.window + 1):t] if t else None)
        n = len(on.P)
        for j in range(n):
            a = t - n + 1 + j
            d, _ = on._lines(j, n)
            assert list(d) == list(dcol + start_shift(a, params.L, True, 5))


@pytest.mark.parametrize("method", ["mul", "min"])
def test_shift_moves_the_first_answers(cl_handle, method):
    """The rule does something: with the shift the first answers differ from the truncated
    lines' (and both backends agree on each, test_online.py's CASES run the default)."""
    S, S_db, S_q = random_problem(23, 30, seed=8)
    a = online_replay(S, S_db, S_q, method=method, calibrate="none")
    b = online_replay(S, S_db, S_q, method=method, calibrate="none", start_lines="truncate")
    assert np.abs(a.S[:, :3] - b.S[:, :3]).max() > 1e-3
    ra = online_replay(S, S_db, S_q, method=method, calibrate="none", backend="numpy")
    rb = online_replay(S, S_db, S_q, method=method, calibrate="none", backend="numpy",
                       start_lines="truncate")
    for dev, ref in ((a, ra), (b, rb)):
        err = np.abs(dev.S.astype(np.float64) - ref.S)
        assert (err.max() < 2e-4) if method == "mul" else (np.mean(err > 2e-4) <= 2e-3)


# ------------------------------------------------------------------------------ calibrate


def test_calibrate_answer_rule():
    a = np.array([0.2, 0.8, 0.4, 0.0], dtype=np.float32)
    c = calibrate_answer(a, "max")
    assert c.dtype == np.float32 and c.max() == 1.0
    assert np.array_equal(np.argsort(c, kind="stable"), np.argsort(a, kind="stable"))
    np.testing.assert_allclose(c, a / 0.8, rtol=1e-7)
    assert np.array_equal(calibrate_answer(a, "none"), a)
    neg = np.array([-0.5, -0.1, -0.3], dtype=np.float32)       # no positive maximum: as it is
    assert np.array_equal(calibrate_answer(neg, "max"), neg)
    zero = np.zeros(4, dtype=np.float32)
    assert np.array_equal(calibrate_answer(zero, "max"), zero)
    tiny = np.array([1e-40, 0.0], dtype=np.float32)            # below float32's normal range
    assert np.array_equal(calibrate_answer(tiny, "max"), tiny)
    mixed = np.array([-2.0, 0.5, 1.0, 2.0], dtype=np.float32)  # negatives scale with the rest
    np.testing.assert_allclose(calibrate_answer(mixed, "max"), mixed / 2.0)


@pytest.mark.parametrize("kw", [{"method": "mul"}, {"method": "min"},
                                {"method": "mul", "candidates": 6}, {"method": "min", "candidates": 6}])
def test_calibrated_answers_are_the_columns_over_their_max(backend, kw):
    """calibrate='max' gives each answered column divided by its max, on every path (the
    OpenCL window, the candidate mode, the float64 reference); the optimisation itself is the
    same (an answer is calibrated only when it is given)."""
    S, S_db, S_q = random_problem(19, 26, seed=13)
    a = online_replay(S, S_db, S_q, backend=backend, **kw)
    b = online_replay(S, S_db, S_q, backend=backend, calibrate="none", **kw)
    want = b.S.astype(np.float64) / b.S.max(axis=0, keepdims=True)
    np.testing.assert_allclose(a.S, want, rtol=2e-7, atol=0)
    assert np.all(a.S.max(axis=0) == 1.0)
    assert a.params["calibrate"] == "max" and b.params["calibrate"] == "none"


def test_plan_checks_the_new_knobs():
    p = make_params(method="mul")
    assert make_plan(p).start_lines == "shift" and make_plan(p).calibrate == "max"
    with pytest.raises(InputError, match="start_lines must be one of shift, truncate"):
        make_plan(p, start_lines="centre")
    with pytest.raises(InputError, match="calibrate must be one of max, none"):
        make_plan(p, calibrate="zscore")
    S, S_db, _ = random_problem(11, 5, seed=1)
    on = prcl.Online(S_db, method="mul", candidates=4)
    assert on.plan.start_lines == "shift" and on.plan.active == 6   # the candidate defaults
    assert not on.params.causal        # centred lines: the shift is 0 (they reach lag ahead)
    assert prcl.Online(S_db, method="mul", backend="numpy").plan.active == 8
    assert prcl.Online(S_db, method="min", backend="numpy").plan.active == 6


# ------------------------------------------------------------------------------ the packaged data

DATASETS = ["gardenspoint_day_left__day_right", "gardenspoint_day_left__night_right",
            "gardenspoint_day_right__night_right", "nordland357_spring__winter"]


def _ap(S, d):
    return metrics.average_precision(S, d["GThard"], d["GTsoft"])


@pytest.mark.parametrize("N", [None, 100], ids=["whole", "first100"])
@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("name", DATASETS)
def test_online_is_as_good_as_batch(cl_handle, name, method, N):
    """Issue 21's bar, pinned: online AP at lag 5 (the defaults) within 0.02 of batch
    centred ICM and never below batch causal ICM, on each packaged dataset and on its first
    100 queries alone (batch then run on the same 100)."""
    d = load_dataset(name)
    if N is not None:
        d = {"S": d["S"][:, :N], "S_db": d["S_db"], "S_q": d["S_q"][:N, :N],
             "GThard": d["GThard"][:, :N], "GTsoft": d["GTsoft"][:, :N]}
    on = _ap(online_replay(d["S"], d["S_db"], d["S_q"], method=method, lag=5).S, d)
    centred = _ap(prcl.optimize(d["S"], d["S_db"], d["S_q"], method=method, preset="paper").S, d)
    causal = _ap(prcl.optimize(d["S"], d["S_db"], d["S_q"], method=method, causal=True, preset="paper").S, d)
    assert on >= centred - 0.02, (on, centred)
    assert on >= causal - 1e-9, (on, causal)
    old = _ap(online_replay(d["S"], d["S_db"], d["S_q"], method=method, lag=5,
                            start_lines="truncate", calibrate="none").S, d)
    assert on >= old - 1e-9                        # the new rules never cost AP here


@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("causal", [True, False])
def test_candidate_mode_shifts_its_lines_too(cl_handle, method, causal):
    """The candidate mode (SPEC 9 per arrival) with the start shift: K >= M is the dense online
    mode exactly (reference 1e-6, host path 2e-4), and the host path equals its float64
    reference with K < M (the same candidate rows: sets chosen with the shifted lines, once
    more when they are complete)."""
    M, N = 29, 30
    S, S_db, S_q = random_problem(M, N, seed=11)[:3]
    kw = dict(method=method, lag=5, causal=causal, q_far=method == "mul",
              q_count=1 if method == "mul" else 200, start_lines="shift", active=6)
    dense = online_replay(S, S_db, S_q, backend="numpy", **kw)
    ref = online_replay(S, S_db, S_q, backend="numpy", candidates=M, **kw)
    np.testing.assert_allclose(ref.S, dense.S, rtol=0, atol=1e-6)
    fast = online_replay(S, S_db, S_q, candidates=10 * M, **kw)
    np.testing.assert_allclose(fast.S, dense.S, rtol=0, atol=2e-4)
    for K in (3, 7):
        r = online_replay(S, S_db, S_q, backend="numpy", candidates=K, **kw)
        f = online_replay(S, S_db, S_q, candidates=K, **kw)
        np.testing.assert_allclose(f.S, r.S, rtol=0, atol=2e-4)
        assert all(np.array_equal(a, b) for a, b in zip(r.candidate_rows, f.candidate_rows))
    t = online_replay(S, S_db, S_q, backend="numpy", candidates=7,
                      **dict(kw, start_lines="truncate"))
    if causal:                         # trailing lines: the shift changes the first columns
        assert not np.array_equal(t.S[:, :3], online_replay(
            S, S_db, S_q, backend="numpy", candidates=7, **kw).S[:, :3])


def test_chosen_at_rule():
    """A column's set is chosen at its arrival and once more when its lines are complete:
    g = 0 with the start shift (trailing lines, lag 5): query a's lines reach lead(a) ahead."""
    from prcl.reference.online_candidates import chosen_at
    lead = lambda a: start_shift(a, 11, True, 5)            # noqa: E731
    # at t = 5 (window of 6: columns 0..5): query 0 (lead 5) is complete, and the newest
    assert chosen_at(5, 6, lead) == [0, 5]
    # at t = 10 (window of 11): queries 5 (lead 5), 6 (4), 7 (3), 8 (2), 9 (1) and the newest
    assert chosen_at(10, 11, lead) == [5, 6, 7, 8, 9, 10]
    assert chosen_at(30, 22, lead) == [21]                  # past the start: the newest only
    centred = lambda a: 5                                   # noqa: E731  g = 5, no shift
    assert chosen_at(30, 22, centred) == [16, 21]
