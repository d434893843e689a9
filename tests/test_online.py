"""prcl.Online / online_replay (SPEC 8): the OpenCL path against the float64 reference of the
same protocol (prcl.reference.OnlineReference), causality, immutability, the end of a stream,
the window, the normalisation range (outliers, offsets, float32 limits), the descriptor mode,
the backoff and the failed state, memory, and the input checks.

Tolerance as in test_opencl_vs_reference.py: `mul` within 2e-4 everywhere; `min` may decide a
strict comparison of nearly equal float32 / float64 values differently, so at most
MIN_FLIP_FRACTION of the answered nodes may differ by more than 2e-4 (and the run's backoffs
and final w_seq must agree).
"""
import os
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

import prcl
import prcl.io
from prcl.errors import DivergenceError, InputError
from prcl.online import Online, make_plan, online_replay
from prcl import reference
from prcl.online.kernels import Launcher, signature
from prcl.online.window import PAD_LEFT, line_defines
from prcl.params import Params, Plan, make_params, online_run

from conftest import load_dataset, random_problem

TOL = 2e-4
MIN_FLIP_FRACTION = 2e-3


def _compare(a, b, method):
    assert a.dtype == np.float32 and a.shape == b.shape
    assert np.all(np.isfinite(a))
    err = np.abs(a.astype(np.float64) - b.astype(np.float64))
    if method == "mul":
        assert err.max() < TOL, f"max abs error {err.max():.3g}"
    else:
        frac = np.mean(err > TOL)
        assert frac <= MIN_FLIP_FRACTION, f"{frac:.4f} of nodes differ (max {err.max():.3g})"


def _both(S, S_db, S_q, **kw):
    dev = online_replay(S, S_db, S_q, **kw)
    ref = online_replay(S, S_db, S_q, backend="numpy", **kw)
    assert (dev.backoffs, dev.w_seq) == (ref.backoffs, ref.w_seq)
    return dev, ref


# ------------------------------------------------------------------------------ the reference

# primes, one off the 16-float vectors, tiny; N crosses the window (and the warm-up of min)
CASES = [(37, 41, "mul", {}), (37, 41, "min", {}), (17, 30, "mul", {"lag": 0}),
         (15, 33, "min", {"lag": 3}), (33, 29, "mul", {"lag": 10}), (5, 26, "min", {"lag": 1}),
         (37, 41, "mul", {"causal": False}), (37, 41, "min", {"causal": False}),
         (23, 40, "mul", {"seq_target": "mean"}), (23, 40, "min", {"seq": False}),
         (29, 37, "mul", {"enhance": "contrast"}), (29, 37, "min", {"enhance": "contrast"}),
         (31, 44, "mul", {"q_far": False, "q_count": 50}), (31, 44, "min", {"warmup": 0, "sweeps": 5}),
         (19, 35, "mul", {"window": 16, "active": 6}), (19, 35, "mul", {"normalize": False}),
         (19, 35, "min", {"s_range": (0.0, 1.0), "q_range": (0.0, 1.0)}),
         (19, 35, "mul", {"s_range": (0.2, 0.8), "q_range": (0.1, 0.9)}),   # clipped
         (23, 40, "mul", {"w_loop_q": 0.0}), (23, 40, "min", {"w_loop_q": 0.0}),
         (23, 40, "mul", {"w_excl_q": 0.0}),
         (29, 37, "mul", {"enhance": "contrast", "normalize": False}),
         (29, 37, "min", {"enhance": "contrast", "normalize": False}),
         (19, 35, "mul", {"s_adapt": "running"}), (19, 35, "min", {"s_adapt": "running"}),
         (31, 44, "min", {"q_count": 10}), (31, 44, "mul", {"q_far": False, "q_count": 10}),
         # issue 21's start shift at its longest (lag 8: up to 8 ahead) and with centred lines
         (29, 37, "mul", {"lag": 8}), (29, 37, "min", {"lag": 7, "causal": False}),
         (29, 37, "mul", {"start_lines": "truncate", "calibrate": "none"})]


@pytest.mark.parametrize("M,N,method,kw", CASES,
                         ids=[f"{m}x{n}-{me}-{'-'.join(f'{k}={v}' for k, v in kw.items()) or 'default'}"
                              for m, n, me, kw in CASES])
def test_opencl_matches_reference(cl_handle, M, N, method, kw):
    S, S_db, S_q = random_problem(M, N, seed=M * 100 + N)
    dev, ref = _both(S, S_db, S_q, method=method, **kw)
    _compare(dev.S, ref.S, method)
    assert dev.latency.shape == (N,) and np.all(dev.latency > 0)
    _compare_sweeps(dev.sweeps, ref.sweeps, method)


def _compare_sweeps(a, b, method):
    """`mul`: the same sweeps at every arrival. `min`: a comparison decided differently in
    float32 moves one node, and with it delta, across tol: at most 2 arrivals may stop one
    sweep earlier or later."""
    a, b = np.asarray(a), np.asarray(b)
    if method == "mul":
        assert list(a) == list(b)
    else:
        diff = np.abs(a - b)
        assert diff.max() <= 1 and np.count_nonzero(diff) <= 2, (list(a), list(b))


@pytest.mark.parametrize("sides", ["db", "q", "none"])
@pytest.mark.parametrize("method", ["mul", "min"])
def test_factor_subsets_match_reference(cl_handle, sides, method):
    S, S_db, S_q = random_problem(21, 30, seed=5)
    S_db = S_db if sides == "db" else None
    S_q = S_q if sides == "q" else None
    dev, ref = _both(S, S_db, S_q, method=method)
    _compare(dev.S, ref.S, method)


@pytest.mark.parametrize("method", ["mul", "min"])
def test_constant_s_q_prefix_matches_reference(cl_handle, method):
    """While every s_q so far is one value, the normalised mean similarity of the far field is
    0: its loop terms vanish but the `mul` exclusion (1 - qbar) acc2 stays (the device dropped
    it: far-field terms were gated on the loop term)."""
    S, S_db, S_q = random_problem(23, 45, seed=9)
    S_q[:30, :30] = 0.5
    for kw in ({}, {"w_loop_q": 0.0}):
        dev, ref = _both(S, S_db, S_q, method=method, q_far=True, **kw)
        _compare(dev.S, ref.S, method)


def test_far_field_exclusion_without_query_loop_on_packaged_data(cl_handle):
    """The reviewer's case, cut down: gp day_right/night_right, w_loop_q = 0."""
    d = load_dataset()
    S, S_db, S_q = d["S"][:60, :50], d["S_db"][:60, :60], d["S_q"][:50, :50]
    dev, ref = _both(S, S_db, S_q, method="mul", w_loop_q=0.0)
    _compare(dev.S, ref.S, "mul")


def test_large_offset_keeps_its_digits(cl_handle):
    """S + 1e5: float32 has ~0.008 steps there; the raw values are stored minus query 0's
    minimum (a float64 offset), so the device still agrees with the float64 reference."""
    S, S_db, S_q = random_problem(23, 30, seed=1)
    for off in (1e5, -3e6):
        for method in ("mul", "min"):
            dev, ref = _both(S + off, S_db, S_q, method=method)
            _compare(dev.S, ref.S, method)
        dev, ref = _both(S + off, S_db, S_q, method="mul", enhance="contrast")
        _compare(dev.S, ref.S, "mul")
        # a fixed range in the input's units goes through the same offset
        dev, ref = _both(S + off, S_db, S_q, method="mul", s_range=(off + 0.1, off + 0.9))
        _compare(dev.S, ref.S, "mul")


def test_values_beyond_float32_are_an_input_error(backend):
    S, S_db, S_q = random_problem(13, 8, seed=2)
    with Online(S_db, lag=2, backend=backend) as on:
        on.add(S[:, 0])
        on.add(S[:, 1], S_q[1, :1])
        bad = S[:, 2].copy()
        bad[4] = 1e39                                    # finite in float64, inf in float32
        with pytest.raises(InputError, match=r"s of query 2 has values beyond float32's range.*\[4\]"):
            on.add(bad, S_q[2, :2])
        bad[4] = -3e38
        on2 = Online(S_db, lag=2, backend=backend)
        first = S[:, 0] + 3e38                           # query 0's minimum about 3e38
        on2.add(first)
        with pytest.raises(InputError, match="too far from query 0's minimum"):
            on2.add(bad, S_q[1, :1])
        on2.close()
        assert on.t == 1                                 # the rejected query is not counted
        on.add(S[:, 2], S_q[2, :2])                      # and the stream goes on
    r = online_replay(S * 1e38, S_db, S_q, lag=2, backend=backend)   # large but in range
    assert np.all(np.isfinite(r.S))


@pytest.mark.parametrize("vec", [1, 4, 8])
def test_other_vector_widths_match_reference(cl_handle, vec):
    """The kernels at the widths of other devices (GPUs get 4), on PoCL (vector_width=)."""
    rng = np.random.default_rng(vec)
    X_db, X_q = rng.standard_normal((23, 5)), rng.standard_normal((27, 5))
    for method in ("mul", "min"):
        S, S_db, S_q = random_problem(21, 30, seed=vec)
        dev = online_replay(S, S_db, S_q, method=method, vector_width=vec)
        ref = online_replay(S, S_db, S_q, method=method, backend="numpy")
        assert (dev.backoffs, dev.w_seq) == (ref.backoffs, ref.w_seq)
        _compare(dev.S, ref.S, method)
        dev = online_replay(X_db=X_db, X_q=X_q, method=method, vector_width=vec)
        ref = online_replay(X_db=X_db, X_q=X_q, method=method, backend="numpy")
        _compare(dev.S, ref.S, method)


@pytest.mark.parametrize("causal", [False, True])
def test_reference_is_batch_icm_when_everything_is_active(causal):
    """With the window, the active set and the query normaliser spanning the whole run, fixed
    ranges and the seq lines centred (causal: trailing), the last arrival's sweeps are SPEC 2
    steps of the batch problem: one sweep from P equals reference.icm_step on the full matrix."""
    S, S_db, S_q = random_problem(13, 17, seed=2)
    for method in ("mul", "min"):
        params = make_params(method=method, tol=0, causal=causal)
        D, Q = reference.normalize(S_db), reference.normalize(S_q)
        # every column active, the window no longer than the run: a Plan make_plan would
        # refuse (its window must hold the active columns' past lines), made directly
        plan = Plan(lag=8, window=17, active=17, sweeps=1, warmup=0, q_count=17, q_far=False,
                    s_range=(S.min(), S.max()), q_range=(S_q.min(), S_q.max()),
                    start_lines="truncate")             # SPEC 3's border rule, as batch
        on = reference.OnlineReference(D, params, plan)
        for t in range(17):
            on.add(S[:, t], S_q[t, :t])
        rng = np.random.default_rng(0)
        P = rng.random(S.shape)
        on.P = [P[:, j].copy() for j in range(17)]
        S_hat = [on.s_norm(r) for r in on.raw]
        got = on._sweep(np.array(on.P), on._Q(), list(range(17)), params.w_seq, S_hat).T
        want = reference.icm_step(P, reference.normalize(S), D, Q, method=method,
                                  w_seq=params.w_seq, L=11, causal=causal)
        assert np.abs(got - want).max() < 1e-12


@pytest.mark.parametrize("method", ["mul", "min"])
def test_query_weights_without_far_field_do_not_fade(method):
    """Without the far field the window's query factors keep the coefficient w / (q_count - 1)
    however long the stream: one sweep over the same window state gives the same result at
    t = 30 and at t = 3000 (with n_q = t + 1 it fell as 1 / t)."""
    S, S_db, S_q = random_problem(13, 30, seed=3)
    params = make_params(method=method, causal=True)
    plan = make_plan(params, lag=5, window=22, active=6, sweeps=2, warmup=0, q_count=200,
                     q_far=False, s_range=(0.0, 1.0), q_range=(0.0, 1.0))
    on = reference.OnlineReference(reference.normalize(S_db), params, plan)
    for t in range(30):
        on.add(S[:, t], S_q[t, max(0, t - 21):t])
    Pw, Q = np.array(on.P), on._Q()
    S_hat = [on.s_norm(r) for r in on.raw]
    act = list(range(16, 22))
    first = on._sweep(Pw, Q, act, on.w, S_hat)
    on.t = 3000
    assert np.array_equal(on._sweep(Pw, Q, act, on.w, S_hat), first)
    on.q_far = True                                        # with the far field n_q does grow
    on.q_count = 1
    assert not np.array_equal(on._sweep(Pw, Q, act, on.w, S_hat), first)


# ------------------------------------------------------------------------------ SPEC 8 rules


CAUSAL_CASES = [("mul", {"lag": 4}), ("min", {"lag": 4}),
                ("mul", {"causal": False, "lag": 2}), ("min", {"causal": False, "lag": 3}),
                ("mul", {"causal": False, "lag": 0}), ("mul", {"enhance": "contrast", "lag": 4}),
                ("min", {"enhance": "contrast", "lag": 1}), ("mul", {"s_adapt": "running", "lag": 4})]


@pytest.mark.parametrize("method,kw", CAUSAL_CASES,
                         ids=[f"{m}-{'-'.join(f'{k}={v}' for k, v in kw.items())}" for m, kw in CAUSAL_CASES])
def test_answers_never_depend_on_later_queries(method, kw, backend):
    """Replay twice with every query after t replaced: each answer given at or before the
    arrival of query t is bit-identical (centred lines with lag < L // 2 included: the line
    then reaches only lag queries ahead)."""
    S, S_db, S_q = random_problem(29, 40, seed=3)
    lag = kw["lag"]
    a = online_replay(S, S_db, S_q, method=method, backend=backend, **kw)
    for t in (4, 17, 31):
        S2, S_q2 = S.copy(), S_q.copy()
        rng = np.random.default_rng(t)
        S2[:, t + 1:] = rng.random((S.shape[0], S.shape[1] - t - 1)) * 3.0 - 1.0
        S_q2[t + 1:, :] = rng.random((S.shape[1] - t - 1, S.shape[1]))
        S_q2[:, t + 1:] = S_q2[t + 1:, :].T
        b = online_replay(S2, S_db, S_q2, method=method, backend=backend, **kw)
        given = t - lag + 1                       # answers for queries 0 .. t - lag
        assert np.array_equal(a.S[:, :given], b.S[:, :given])
        assert not np.array_equal(a.S[:, given:], b.S[:, given:])   # the later ones did change


@pytest.mark.parametrize("method,kw", [("mul", {}), ("min", {}), ("mul", {"causal": False, "lag": 3}),
                                       ("mul", {"enhance": "contrast"})])
def test_descriptor_answers_never_depend_on_later_queries(cl_handle, method, kw):
    rng = np.random.default_rng(1)
    X_db, X_q = rng.standard_normal((23, 6)), rng.standard_normal((40, 6))
    lag = kw.get("lag", 5)
    a = online_replay(X_db=X_db, X_q=X_q, method=method, **kw)
    for t in (6, 20, 33):
        X2 = X_q.copy()
        X2[t + 1:] = rng.standard_normal((40 - t - 1, 6)) * 10
        b = online_replay(X_db=X_db, X_q=X2, method=method, **kw)
        given = t - lag + 1
        assert np.array_equal(a.S[:, :given], b.S[:, :given])
        assert not np.array_equal(a.S[:, given:], b.S[:, given:])


@pytest.mark.parametrize("method", ["mul", "min"])
def test_returned_answers_are_never_modified(cl_handle, method):
    S, S_db, S_q = random_problem(23, 36, seed=4)
    got, copies = [], []
    with Online(S_db, method=method, lag=3) as on:
        for t in range(S.shape[1]):
            a = on.add(S[:, t], S_q[t, :t])
            if t < 3:
                assert a is None
            else:
                assert a.dtype == np.float32 and a.shape == (23,)
                got.append(a)
                copies.append(a.copy())
        rest = on.flush()
    assert len(rest) == 3
    for a, c in zip(got, copies):
        assert np.array_equal(a, c)
    # the online matrix is exactly those answers, column by column
    r = online_replay(S, S_db, S_q, method=method, lag=3)
    assert np.array_equal(r.S[:, :len(got)], np.stack(got, axis=1))
    assert np.array_equal(r.S[:, len(got):], np.stack(rest, axis=1))


def test_flush_ends_the_stream(backend):
    """A column, once answered, never changes: after flush() (which answered the pending
    columns) neither add() nor flush() is accepted."""
    S, S_db, S_q = random_problem(19, 12, seed=3)
    with Online(S_db, lag=5, backend=backend) as on:
        for t in range(10):
            on.add(S[:, t], S_q[t, :t])
        assert len(on.flush()) == 5
        with pytest.raises(InputError, match="the stream has ended: flush"):
            on.add(S[:, 10], S_q[10, :10])
        with pytest.raises(InputError, match="the stream has ended"):
            on.flush()
        assert on.t == 9


def test_lag_zero_answers_at_once(cl_handle):
    S, S_db, S_q = random_problem(19, 25, seed=6)
    with Online(S_db, lag=0) as on:
        for t in range(25):
            assert on.add(S[:, t], S_q[t, :t]) is not None
        assert on.flush() == []
        assert len(on.latency) == 25


def test_flush_with_fewer_queries_than_the_lag(backend):
    S, S_db, S_q = random_problem(11, 3, seed=7)
    with Online(S_db, lag=5, backend=backend) as on:
        for t in range(3):
            assert on.add(S[:, t], S_q[t, :t]) is None
        rest = on.flush()
    assert len(rest) == 3 and all(r.shape == (11,) for r in rest)
    r = online_replay(S, S_db, S_q, lag=5, backend=backend)
    assert np.array_equal(r.S, np.stack(rest, axis=1))


def test_only_the_window_of_s_q_is_used(cl_handle):
    """Similarities to queries older than the window change nothing."""
    S, S_db, S_q = random_problem(17, 40, seed=8)
    W = 22
    outs = []
    for junk in (False, True):
        with Online(S_db, lag=5, window=W) as on:
            cols = []
            for t in range(40):
                sq = S_q[t, :t].copy()
                if junk and t > W - 1:
                    sq[:t - (W - 1)] = 1e6              # beyond the window: ignored
                a = on.add(S[:, t], sq)
                if a is not None:
                    cols.append(a)
            outs.append(np.stack(cols, axis=1))
    assert np.array_equal(outs[0], outs[1])


@pytest.mark.parametrize("method", ["mul", "min"])
def test_memory_does_not_grow_with_the_stream(cl_handle, method):
    """Host allocations (tracemalloc: numpy arrays, Python objects) after the first windows
    stay flat over a long stream, apart from the 8-byte latency and the per-arrival counters;
    the device buffers are the ones allocated at the start."""
    M, N = 17, 600
    S, S_db, S_q = random_problem(M, 60, seed=10)
    with Online(S_db, lag=5, method=method) as on:
        W = on.plan.window
        feed = lambda t: (S[:, t % 60], S_q[t % 60, :][np.arange(t - min(t, W - 1), t) % 60])  # noqa: E731
        for t in range(3 * W):
            on.add(*feed(t))
        bufs = on._dev.buffers()
        tracemalloc.start()
        try:
            before = tracemalloc.get_traced_memory()[0]
            for t in range(3 * W, N):
                on.add(*feed(t))
            grown = tracemalloc.get_traced_memory()[0] - before
        finally:
            tracemalloc.stop()
        n = N - 3 * W
        per_query = 8 + 3 * 4 + 2          # latency (double), sweeps_done / total (int), stopped
        assert grown < n * per_query + 64 * 1024, f"{grown} bytes over {n} queries"
        assert on._dev.buffers() == bufs


def test_window_default_and_bounds():
    p = make_params(method="mul", causal=True)
    plan = make_plan(p, lag=5)
    # max(lag + 1, L // 2 + 1), + 2 for mul (issue 21)
    assert plan.active == 8 and plan.window >= plan.active + 10      # causal lines: L - 1 back
    assert make_plan(p, lag=0).active == 8 and make_plan(p, lag=8).active == 11
    assert make_plan(make_params(method="mul", L=5), lag=0).active == 5
    q = make_params(method="min", causal=True)
    assert make_plan(q, lag=5).active == 6 and make_plan(q, lag=8).active == 9
    centred = make_plan(make_params(method="mul", causal=False), lag=5)
    assert centred.window >= centred.active + 5
    with pytest.raises(InputError, match="window must be >="):
        make_plan(p, lag=5, window=10)
    with pytest.raises(InputError, match="active must be >= lag"):
        make_plan(p, lag=5, active=3)
    assert make_plan(make_params(method="min"), lag=5).warmup == make_plan(make_params(method="min"), lag=5).window
    assert make_plan(p, lag=5).warmup == 0


# ------------------------------------------------------------------------------ descriptors


@pytest.mark.parametrize("method", ["mul", "min"])
def test_descriptor_mode_matches_similarity_mode(cl_handle, method):
    rng = np.random.default_rng(11)
    X_db, X_q = rng.standard_normal((41, 9)), rng.standard_normal((38, 9))
    a = online_replay(X_db=X_db, X_q=X_q, method=method)
    S, S_db, S_q = prcl.icm.descriptors.similarities(X_db, X_q)
    b = online_replay(S, S_db, S_q, method=method)
    ref = online_replay(X_db=X_db, X_q=X_q, method=method, backend="numpy")
    _compare(a.S, b.S, method)
    _compare(a.S, ref.S, method)
    assert a.backoffs == b.backoffs == ref.backoffs


def test_descriptor_mode_with_more_dimensions_than_images(cl_handle):
    rng = np.random.default_rng(12)
    X_db, X_q = rng.standard_normal((20, 50)), rng.standard_normal((30, 50))   # d > M: reduced rank
    a = online_replay(X_db=X_db, X_q=X_q, method="mul")
    ref = online_replay(X_db=X_db, X_q=X_q, method="mul", backend="numpy")
    _compare(a.S, ref.S, "mul")


# ------------------------------------------------------------------------------ backoff


@pytest.mark.parametrize("method", ["mul", "min"])
def test_backoff_matches_reference(cl_handle, method):
    """A large w_seq diverges: the run backs off (SPEC 4) like the reference does."""
    S, S_db, S_q = random_problem(27, 40, seed=13)
    dev, ref = _both(S, S_db, S_q, method=method, w_seq=3.0)
    assert dev.backoffs >= 5 and dev.w_seq < 2.5
    _compare(dev.S, ref.S, method)


def test_min_paper_weight_backs_off_in_the_warm_up(cl_handle):
    """`min` with w_seq = 0.2 is unstable on a sequence (as in batch): the warm-up shows it."""
    d = np.load(prcl.io.packaged_path("gardenspoint_day_right__night_right"))
    S, S_db, S_q = d["S"][:60, :40], d["S_db"][:60, :60], d["S_q"][:40, :40]
    r = online_replay(S, S_db, S_q, method="min")
    assert r.backoffs == 1 and r.w_seq == 0.1


def test_nothing_left_to_back_off_is_an_error(cl_handle):
    S, S_db, S_q = random_problem(9, 12, seed=14)
    with pytest.raises(DivergenceError, match="non-finite"):
        online_replay(S * 3e38, S_db, S_q, normalize=False, seq=False)


def test_a_failed_object_refuses_work(monkeypatch, backend):
    """After a DivergenceError the window is half-advanced: the object is marked failed. (The
    float64 reference cannot overflow on inputs within float32's range, so its sweep is made
    non-finite by hand; the device overflows float32 on S * 3e38.)"""
    S, S_db, S_q = random_problem(9, 12, seed=14)
    on = Online(S_db, normalize=False, seq=False, backend=backend)
    if backend == "opencl":
        scale = 3e38
    else:
        scale = 1.0
        on.add(S[:, 0], S_q[0, :0])
        monkeypatch.setattr(on._ref, "_sweep", lambda *a, **k: np.full((1, 9), np.inf))
    with pytest.raises(DivergenceError, match="non-finite"):
        for t in range(on.t + 1, 12):
            on.add(S[:, t] * scale, S_q[t, :t])
    for call in (lambda: on.add(S[:, 0] * 0.5, np.zeros(on.t + 1)), on.flush):
        with pytest.raises(InputError, match=r"failed \(DivergenceError at query \d+\); start a new one"):
            call()
    on.close()


# ------------------------------------------------------------------------------ errors


@pytest.fixture
def on(cl_handle):
    S, S_db, S_q = random_problem(13, 8, seed=15)
    o = Online(S_db, lag=2)
    o.add(S[:, 0])
    o.add(S[:, 1], S_q[1, :1])
    yield o
    o.close()


@pytest.mark.parametrize("call,match", [
    (lambda o: o.add(np.zeros(12), np.zeros(2)), "s must have 13 values"),
    (lambda o: o.add(np.zeros((13, 1)), np.zeros(2)), "s must be a 1-D vector"),
    (lambda o: o.add(np.full(13, np.nan), np.zeros(2)), "s has non-finite"),
    (lambda o: o.add(np.zeros(13), np.zeros(3)), "s_q has 3 values but only 2 queries came before"),
    (lambda o: o.add(np.zeros(13), np.zeros(1)), "s_q must hold the similarities to the 2 most recent"),
    (lambda o: o.add(np.zeros(13)), "s_q missing at query 2"),
    (lambda o: o.add(np.zeros(13), np.array(["a", "b"])), "s_q must hold real numbers"),
    (lambda o: o.add(x=np.zeros(4)), "x needs an Online built with X_db"),
    (lambda o: o.add(), "s .* is required"),
])
def test_add_errors(on, call, match):
    with pytest.raises(InputError, match=match):
        call(on)
    assert on.t == 1                               # a rejected query is not counted


def test_s_q_given_later_is_an_error(cl_handle):
    with Online(lag=1) as o:
        o.add(np.arange(5.0))
        o.add(np.arange(5.0))
        with pytest.raises(InputError, match="s_q given at query 2 but not at query 1"):
            o.add(np.arange(5.0), np.zeros(2))


def test_descriptor_mode_errors(cl_handle):
    rng = np.random.default_rng(16)
    with Online(X_db=rng.standard_normal((10, 4))) as o:
        with pytest.raises(InputError, match="pass the query descriptor as x="):
            o.add(np.zeros(10))
        with pytest.raises(InputError, match="descriptor length d = 4"):
            o.add(x=np.zeros(5))
        with pytest.raises(InputError, match="all-zero descriptor"):
            o.add(x=np.zeros(4))


@pytest.mark.parametrize("kw,match", [
    ({"lag": -1}, "lag must be >= 0"),
    ({"lag": 2.5}, "lag must be an integer"),
    ({"window": 5}, "window must be >="),
    ({"active": 1, "lag": 3}, "active must be >= lag"),
    ({"sweeps": 0}, "sweeps must be >= 1"),
    ({"enhance": "seqslam"}, "not available online"),
    ({"enhance": "sharpen"}, "enhance must be one of"),
    ({"lags": 3}, "unknown online parameter 'lags'"),
    ({"vector_width": 3}, "vector_width must be one of 1, 2, 4, 8, 16"),
    ({"params": {"method": "min"}}, "params must be a prcl.Params"),
    ({"plan": {"lag": 3}}, "plan must be a prcl.params.Plan"),
    ({"method": "max"}, "method must be one of"),
    ({"backend": "cuda"}, "backend must be one of"),
    ({"s_range": (1.0, 1.0)}, "s_range must be finite with lo < hi"),
    ({"q_range": "ab"}, "q_range must be a pair"),
    ({"s_adapt": "always"}, "s_adapt must be one of freeze, running"),
    ({"normalize": False, "s_range": (0, 2)}, "s_range needs normalize=True"),
    ({"normalize": False, "q_range": (0, 2)}, "q_range needs normalize=True"),
    ({"backend": "numpy", "normalize": False, "s_range": (0, 2)}, "s_range needs normalize=True"),
    ({"L": 4}, "L must be odd"),
])
def test_constructor_errors(cl_handle, kw, match):
    S, S_db, _ = random_problem(13, 8, seed=17)
    with pytest.raises(InputError, match=match):
        Online(S_db, **kw)


def test_s_db_checks(cl_handle):
    with pytest.raises(InputError, match="S_db must be M x M"):
        Online(np.zeros((3, 4)))
    with pytest.raises(InputError, match="S_db is constant"):
        Online(np.ones((4, 4)))
    with pytest.raises(InputError, match="give S_db or X_db, not both"):
        Online(np.eye(3), X_db=np.eye(3))


def test_every_kernel_is_built_in_the_constructor(cl_handle, monkeypatch):
    """No program build (and no kernel object) inside add(), also without S_db (M unknown
    until the first query) and in descriptor mode."""
    rng = np.random.default_rng(3)
    S, S_db, S_q = random_problem(13, 30, seed=3)
    X_db, X_q = rng.standard_normal((13, 4)), rng.standard_normal((30, 4))
    for method in ("mul", "min"):
        for kind in ("none", "db", "x"):
            kw = {"X_db": X_db} if kind == "x" else {}
            on = Online(S_db if kind == "db" else None, method=method, enhance="contrast", **kw)
            calls = []
            monkeypatch.setattr(cl_handle, "kernel", lambda *a, **k: calls.append(a))
            monkeypatch.setattr(cl_handle, "program", lambda *a, **k: calls.append(a))
            for t in range(30):
                on.add(x=X_q[t]) if kind == "x" else on.add(S[:, t], S_q[t, max(0, t - 21):t])
            on.close()
            monkeypatch.undo()
            assert calls == [], (method, kind)


def test_closed_object_refuses_work(cl_handle):
    S, S_db, S_q = random_problem(13, 8, seed=18)
    o = Online(S_db)
    o.close()
    with pytest.raises(InputError, match="closed"):
        o.add(S[:, 0])
    with pytest.raises(InputError, match="closed"):
        o.flush()


def test_replay_checks(cl_handle):
    S, S_db, S_q = random_problem(13, 8, seed=19)
    with pytest.raises(InputError, match="S_db must be M x M"):
        online_replay(S, S_db[:5, :5], S_q)
    with pytest.raises(InputError, match="X_db and X_q go together"):
        online_replay(X_db=np.eye(4))
    with pytest.raises(InputError, match="not both"):
        online_replay(S, X_db=np.eye(13), X_q=np.eye(8))
    r = online_replay(S, S_db, S_q, lag=2)
    assert isinstance(r, prcl.Result) and r.params["lag"] == 2 and r.S.shape == (13, 8)
    assert r.iterations == int(r.sweeps.sum())          # no backoff: every sweep counts once
    assert r.converged == (r.converged_queries == 8)


def test_iterations_and_convergence_semantics(backend):
    """iterations: every sweep run, those before a backoff included; sweeps: per arrival,
    after its last backoff; converged: every arrival stopped on SPEC 4's tol rule."""
    S, S_db, S_q = random_problem(27, 40, seed=13)
    r = online_replay(S, S_db, S_q, w_seq=3.0, backend=backend)      # backs off
    assert r.backoffs >= 1 and r.iterations > int(r.sweeps.sum())
    assert not r.converged and r.converged_queries < 40             # 2 sweeps: rarely below tol
    easy = online_replay(S, S_db, S_q, sweeps=200, tol=1e-2, backend=backend)
    assert easy.converged and easy.converged_queries == 40
    assert easy.iterations == int(easy.sweeps.sum()) and np.all(easy.sweeps < 200)


# ------------------------------------------------------------------------------ Params + Plan


def test_params_and_plan_objects_are_the_keywords(backend):
    """Online(params=Params, plan=make_plan(...)) is the keyword form; overrides go to the
    object that owns the name; a given Plan is resolved again for other Params."""
    S, S_db, S_q = random_problem(19, 30, seed=20)
    params = Params(method="min", causal=True, max_iter=10, w_excl_q=10.0)
    plan = make_plan(params, lag=3, sweeps=4)
    a = online_replay(S, S_db, S_q, params=params, plan=plan, backend=backend)
    b = online_replay(S, S_db, S_q, method="min", w_excl_q=10.0, lag=3, sweeps=4, backend=backend)
    assert np.array_equal(a.S, b.S) and a.params == b.params
    # overrides on top of the objects
    c = online_replay(S, S_db, S_q, params=params.replace(w_excl_q=20.0), plan=plan, lag=4,
                      backend=backend)
    d = online_replay(S, S_db, S_q, params=params, plan=plan, w_excl_q=20.0, lag=4,
                      backend=backend)
    assert np.array_equal(c.S, d.S) and d.params["lag"] == 4 and d.params["sweeps"] == 4
    assert d.params["active"] == 6                  # re-resolved: max(lag + 1, L // 2 + 1)


def test_online_defaults_apply_without_params():
    """params=None: causal=True and max_iter=10 (online's defaults); a given Params is taken as
    it is (batch's causal=False, max_iter=200), and its plan follows (centred window)."""
    p, plan = online_run(None, None, {"method": "min", "lag": 2})
    assert (p.causal, p.max_iter, p.method, plan.lag) == (True, 10, "min", 2)
    p2, plan2 = online_run(Params(method="min"), None, {"lag": 2})
    assert (p2.causal, p2.max_iter) == (False, 200)
    assert plan2.window == max(plan2.active + 10 - 2, 22)
    p3, _ = online_run(None, None, {"causal": False, "max_iter": 3})
    assert (p3.causal, p3.max_iter) == (False, 3)
    assert make_plan(p, **dict(plan.knobs)) == plan            # knobs give the plan again
    with pytest.raises(InputError, match="unknown online parameter 'sweep'.*lag, window"):
        online_run(None, None, {"sweep": 2})


def test_reference_takes_the_same_objects():
    """OnlineReference(D, params, plan): the numpy backend is that object, step by step."""
    S, S_db, S_q = random_problem(17, 25, seed=21)
    params, plan = online_run(None, None, {"method": "mul", "lag": 2})
    ref = reference.OnlineReference(reference.normalize(S_db), params, plan)
    cols = [ref.add(S[:, t], S_q[t, max(0, t - plan.window + 1):t] if t else None)
            for t in range(25)]
    got = np.stack([c for c in cols if c is not None] + ref.flush(), axis=1)
    want = online_replay(S, S_db, S_q, params=params, plan=plan, backend="numpy").S
    assert np.array_equal(got, want)


# ------------------------------------------------------------------------------ typed launches


ONLINE_KERNELS = {"window.cl": ["prcl_online_sweep", "prcl_online_arrive", "prcl_online_reset",
                                "prcl_online_affine", "prcl_online_acc_affine"],
                  "dense_side.cl": ["prcl_online_db"],
                  "descriptor_side.cl": ["prcl_online_lr_compress", "prcl_online_lr_reduce",
                                         "prcl_online_lr_expand", "prcl_online_dots",
                                         "prcl_online_pack"]}


def test_signatures_are_read_from_the_prototypes():
    sig = signature("window.cl", "prcl_online_sweep")
    names = [n for n, _, _ in sig]
    letters = {n: letter for n, letter, _ in sig}
    assert len(sig) == 34 and names[:3] == ["M", "ms", "W"] and names[-1] == "scratch"
    assert names[7] == "t0"
    assert letters["lo"] == "f" and letters["pa"] == "b" and letters["slot"] == "i"
    assert [n for n, _, local in sig if local] == ["scratch"]
    assert [letter for _, letter, _ in signature("lowrank.cl", "prcl_min_scan")] == list("iiibbbbffllb")
    with pytest.raises(ValueError, match="has no kernel"):
        signature("window.cl", "prcl_nothing")


def test_keyword_launches_check_every_name(cl_handle):
    """Each online kernel builds with the types of its prototype (Kernel checks the count
    against the built kernel); a missing or unknown argument name is a TypeError."""
    defines = {"PRCL_V": 4, "PRCL_PADL": PAD_LEFT, "PRCL_MIN": 0, "PRCL_DB_MODE": 0,
               "PRCL_CLIP_LO": "-1.0f", "PRCL_CLIP_HI": "2.0f", "PRCL_DB_ROWS": 1,
               "PRCL_DB_COLS": 1, "PRCL_LR_ROWS": 2, **line_defines(11, True, 5, False)}
    for file, names in ONLINE_KERNELS.items():
        for name in names:
            k = Launcher.build(cl_handle, file, name, defines)
            assert len(k.names) == k.kernel.kernel.num_args
    k = Launcher.build(cl_handle, "window.cl", "prcl_online_acc_affine", defines)
    buf = cl_handle.cl.Buffer(cl_handle.context, cl_handle.cl.mem_flags.READ_WRITE, 4 * 64)
    with pytest.raises(TypeError, match="argument 'n' missing"):
        k((1,), M=1, ms=32, acc=buf, ca=1.0, cb=0.0)
    with pytest.raises(TypeError, match="no argument"):
        k((1,), M=1, ms=32, acc=buf, ca=1.0, cb=0.0, n=1.0, extra=1)
    buf.release()


# ------------------------------------------------------------------------------ first launches

FIRST_LAUNCH_CHILD = r"""
import os, sys
import numpy as np
import prcl

def files():
    return {os.path.join(r, f) for r, _, fs in os.walk(os.environ["POCL_CACHE_DIR"]) for f in fs
            if f.endswith(".so")}

rng = np.random.default_rng(0)
M, N = 41, 30
S = rng.random((M, N)); S_db = rng.random((M, M)); S_db = (S_db + S_db.T) / 2
S_q = rng.random((N, N)); S_q = (S_q + S_q.T) / 2
X_db, X_q = rng.standard_normal((M, 6)), rng.standard_normal((N, 6))
for name, make, feed in [
        ("mul S_db", lambda: prcl.Online(S_db, method="mul"), lambda on, t: on.add(S[:, t], S_q[t, max(0, t - 21):t])),
        ("min X_db", lambda: prcl.Online(X_db=X_db, method="min"), lambda on, t: on.add(x=X_q[t])),
        ("min contrast, no S_db", lambda: prcl.Online(method="min", enhance="contrast"),
         lambda on, t: on.add(S[:, t], S_q[t, max(0, t - 21):t]))]:
    on = make()
    built = files()
    for t in range(N):
        feed(on, t)
    on.close()
    new = sorted(os.path.relpath(f, os.environ["POCL_CACHE_DIR"]) for f in files() - built)
    print(f"{name}: {len(built)} work-group functions after the constructor, {len(new)} in add(): {new}")
"""


def test_no_compilation_in_add_with_an_empty_kernel_cache(cl_handle, tmp_path):
    """PoCL compiles a kernel's work-group function (one per local size) at its first launch,
    into its kernel cache: with an empty cache (POCL_CACHE_DIR, a new process) every such
    file must exist after the constructor (its dummy launches), none may appear in add()."""
    if not cl_handle.is_pocl:
        pytest.skip("the kernel cache check reads PoCL's cache")
    env = dict(os.environ, POCL_CACHE_DIR=str(tmp_path))
    r = subprocess.run([sys.executable, "-c", FIRST_LAUNCH_CHILD], env=env, text=True,
                       capture_output=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 3, r.stdout
    for line in lines:
        assert " 0 in add(): []" in line, line


# ------------------------------------------------------------------------------ quality (issue 21)

#: Online AP at lag 5 on the packaged data with the default parameters (S_db and S_q), as
#: measured (benchmarks/bench_online.py --lags, README-online.md): whole streams, and the
#: first 100 queries of each dataset alone. A regression guard: the issue-21 bar (within 0.02
#: of batch centred) is not met everywhere (Nordland, both methods; see the README).
ONLINE_AP = {"gardenspoint_day_left__day_right": {"mul": (0.872, 0.845), "min": (0.993, 0.986)},
             "gardenspoint_day_left__night_right": {"mul": (0.869, 0.877), "min": (0.991, 0.981)},
             "gardenspoint_day_right__night_right": {"mul": (0.971, 0.983), "min": (1.000, 1.000)},
             "nordland357_spring__winter": {"mul": (0.771, 0.547), "min": (0.852, 0.730)}}


@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("name", sorted(ONLINE_AP))
def test_online_quality_on_packaged_data(cl_handle, name, method):
    """Whole stream: the pinned AP (to 0.005) and not below batch causal by more than 0.01;
    the first 100 queries alone: the pinned AP."""
    d = load_dataset(name)
    ap = lambda S, n=None: prcl.metrics.average_precision(   # noqa: E731
        S, d["GThard"][:, :n], d["GTsoft"][:, :n])
    whole, first100 = ONLINE_AP[name][method]
    got = ap(online_replay(d["S"], d["S_db"], d["S_q"], method=method).S)
    assert got >= whole - 0.005, f"{name} {method}: online AP {got:.3f}, pinned {whole:.3f}"
    causal = ap(prcl.optimize(d["S"], d["S_db"], d["S_q"], method=method, causal=True, preset="paper").S)
    assert got >= causal - 0.01, f"{name} {method}: online {got:.3f} < batch causal {causal:.3f}"
    got = ap(online_replay(d["S"][:, :100], d["S_db"], d["S_q"][:100, :100], method=method).S, 100)
    assert got >= first100 - 0.005, f"{name} {method}, first 100: {got:.3f}, pinned {first100:.3f}"
