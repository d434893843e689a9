"""accelerate=True (prcl/accelerate.py): SPEC 4's fixed point in fewer iterations.

What is tested:
- the loop rules with a scripted stepper (exact): the stopping test is always on the plain
  update, the converged / last-of-budget update is kept as it is, a divergence after an
  extrapolated iterate redoes the same w_seq plainly (no backoff), one before any
  extrapolation backs off as SPEC 4 does;
- the Chebyshev weights (recurrence, rho raised on slow decay, plain fallback without progress);
- real runs on both backends, dense and descriptor mode, `mul`: the accelerated result equals
  the plain SPEC result within max(10 tol, 2 tol / (1 - rho)) (max abs), rho the plain run's
  final decay rate of delta (a run that stops at delta < tol is up to tol / (1 - rho) from the
  fixed point: measured 3.1e-3 for the plain run on Gardens Point, rho 0.97), and within
  max(10 tol, tol / (1 - rho)) of the float64 fixed point (numpy, tol 1e-9), with fewer
  iterations where the plain run needs more than ~20;
- backoffs: the same final w_seq and number of backoffs as the plain run, also when the
  divergence shows only after extrapolated iterates;
- `min` is refused: its update is discontinuous, and the accelerated iterates settle on another
  fixed point (measured: 36 % of the Nordland entries differ by > 1e-3 from the plain result,
  against 12 % between two plain implementations).
"""
import copy
import math

import numpy as np
import pytest

import prcl
from prcl.icm.accelerate import RHO_BIAS, RHO_MAX, WARMUP, Chebyshev, omega_limit
from prcl.errors import InputError
from prcl.icm.loop import run_icm
from prcl.params import make_params

from conftest import load_dataset, random_problem

TOL = 1e-4
BOUND = 10 * TOL


# ----------------------------------------------------------------------------------------------
# parameters

def test_accelerate_is_a_validated_parameter():
    assert make_params().accelerate is False
    assert make_params(accelerate=True).accelerate is True
    assert make_params(accelerate=np.bool_(True)).accelerate is True
    for bad in (1, 0, "yes", None, 1.0):
        with pytest.raises(InputError, match="accelerate must be True or False"):
            make_params(accelerate=bad)
    S, S_db, S_q = random_problem(6, 7, seed=1)
    with pytest.raises(InputError, match="accelerate"):
        prcl.optimize(S, S_db, S_q, accelerate="on", preset="paper")
    X = np.random.default_rng(0).standard_normal((6, 3))
    with pytest.raises(InputError, match="accelerate"):
        prcl.optimize_descriptors(X, X, accelerate=2, preset="paper")


@pytest.mark.parametrize("call", ["params", "optimize", "descriptors"])
def test_min_is_refused(call):
    S, S_db, S_q = random_problem(6, 7, seed=2)
    with pytest.raises(InputError, match="method 'mul' only"):
        if call == "params":
            make_params(method="min", accelerate=True)
        elif call == "optimize":
            prcl.optimize(S, S_db, S_q, method="min", accelerate=True, preset="paper")
        else:
            X = np.random.default_rng(0).standard_normal((6, 3))
            prcl.optimize_descriptors(X, X, method="min", accelerate=True, preset="paper")


# ----------------------------------------------------------------------------------------------
# the Chebyshev weights

def test_weights_follow_the_chebyshev_recurrence():
    rho = 0.8
    c = Chebyshev(rho0=rho, window=10 ** 6)        # no adaptation
    got = [c.next_omega(0.5 ** k) for k in range(12)]
    want = [1.0, 1.0 / (1 - rho ** 2 / 2)]
    for _ in range(10):
        want.append(1.0 / (1 - rho ** 2 * want[-1] / 4))
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert abs(got[-1] - omega_limit(rho)) < 1e-6
    assert c.extrapolated and not c.raised


def test_rho_is_raised_when_delta_decays_slower_than_predicted():
    c = Chebyshev(rho0=0.8, window=5)
    deltas = [0.95 ** k for k in range(40)]            # a slowest mode at 0.95 per update
    omegas = [c.next_omega(d) for d in deltas]
    assert c.raised and c.rho > 0.9
    lim = omega_limit(0.8)
    r = 0.95
    # the first raise solves z^2 - omega lambda z + (omega - 1) = 0 for the measured rate z = r
    assert c.raised[0][1] == pytest.approx((r * r + lim - 1) / (lim * r), rel=1e-9)
    assert all(1.0 <= w < 2.0 for w in omegas)


def test_no_progress_takes_plain_steps_then_a_new_cycle():
    c = Chebyshev(rho0=0.8, window=5)
    omegas = [c.next_omega(d) for d in [1.0, 0.5, 0.25] + [0.25] * 20]   # stalls after 3 updates
    assert c.extrapolated and c.restarts >= 1
    assert omegas[1] > 1.0 and omegas[8] == 1.0      # the stall: a plain step
    # a new cycle starts as for a fresh controller: omega_1 = 1 (warm-up), then omega_2
    c = Chebyshev(window=5)
    stall = [0.5 ** k for k in range(8)] + [0.004] * 12
    omegas = [c.next_omega(d) for d in stall]
    assert c.restarts >= 1 and c.extrapolated and not c.active
    assert all(w == 1.0 for w in omegas[-WARMUP:])   # plain while delta does not decrease
    tail = [0.004 * 0.9 ** k for k in range(1, 12)]
    omegas = [c.next_omega(d) for d in tail]
    assert c.active and omegas[-1] > 1.0             # extrapolating again on the tail


def test_rho_may_reach_a_slow_tail():
    """The tail of a large candidate `mul` run decays at ~0.999 per update: rho follows it above
    0.99 (up to RHO_MAX)."""
    c = Chebyshev(rho0=0.9, window=5)
    omegas = [c.next_omega(0.9993 ** k) for k in range(400)]
    assert 0.99 < c.rho <= RHO_MAX and all(1.0 <= w < 2.0 for w in omegas)


def test_growing_delta_keeps_plain_steps():
    c = Chebyshev()                                      # measured start, WARMUP plain updates
    grow = [0.5 * 1.1 ** k for k in range(12)]
    assert all(c.next_omega(d) == 1.0 for d in grow) and not c.extrapolated
    # it starts once the two-step rate is below 1, with rho = that rate + RHO_BIAS
    w = c.next_omega(grow[-1] * 0.5)
    rate = math.sqrt(grow[-1] * 0.5 / grow[-2])
    assert c.extrapolated and c.rho == pytest.approx(rate + RHO_BIAS)
    assert w == pytest.approx(1.0 / (1.0 - c.rho ** 2 / 2.0))


# ----------------------------------------------------------------------------------------------
# the loop rules, with a scripted stepper

class Scripted:
    """A stepper whose step() returns scripted deltas; it records what the loop asks of it."""

    def __init__(self, deltas):
        self.deltas = list(deltas)
        self.calls = []

    def reset(self):
        self.calls.append("reset")

    def step(self, w):
        self.calls.append(("step", w))
        return self.deltas.pop(0)

    def commit(self):
        self.calls.append("commit")

    def extrapolate(self, omega):
        self.calls.append(("extrapolate", round(omega, 6)))


def run(deltas, **kw):
    st = Scripted(deltas)
    out = run_icm(st, make_params(accelerate=True, **kw))
    return out, st.calls


def test_plain_run_never_extrapolates():
    st = Scripted([0.5, 0.3, 0.2, 5e-5])
    run_icm(st, make_params(accelerate=False))
    assert not any(isinstance(c, tuple) and c[0] == "extrapolate" for c in st.calls)


DECAY = [0.5, 0.4, 0.3, 0.2, 0.15]                 # WARMUP plain updates, then one extrapolated


def kinds(calls):
    return [c if c in ("commit", "reset") else c[0] for c in calls if c == "commit" or c == "reset"
            or c[0] == "extrapolate"]


def test_warmup_plain_then_extrapolated_and_the_converged_update_kept():
    assert WARMUP == 4
    (its, conv, w, backoffs, delta), calls = run(DECAY + [0.1, 0.05, 5e-5])
    assert conv and its == 8 and backoffs == 0 and delta == 5e-5
    assert kinds(calls) == ["reset"] + ["commit"] * 4 + ["extrapolate"] * 3 + ["commit"]


def test_last_update_of_the_budget_is_kept():
    (its, conv, *_), calls = run(DECAY + [0.1, 0.05, 0.04], max_iter=8, tol=0.0)
    assert its == 8 and not conv and calls[-1] == "commit" and "extrapolate" in kinds(calls)


def test_divergence_after_extrapolation_redoes_the_same_weight_plainly():
    deltas = DECAY + [2.5,                            # diverged after an extrapolated iterate
                      0.5, 0.4, 0.3, 0.2, 0.1, 5e-5]  # the plain redo converges
    (its, conv, w, backoffs, _), calls = run(deltas)
    assert conv and backoffs == 0 and w == 0.5 and its == 12
    assert kinds(calls) == (["reset"] + ["commit"] * 4 + ["extrapolate"] + ["reset"] + ["commit"] * 6)
    assert all(c == ("step", 0.5) for c in calls if isinstance(c, tuple) and c[0] == "step")


def test_divergence_before_any_extrapolation_backs_off_as_spec():
    (its, conv, w, backoffs, _), calls = run([0.5, 3.0, 0.5, 0.4, 5e-5])
    assert backoffs == 1 and w == 0.4 and conv and "extrapolate" not in kinds(calls)
    # the plain redo diverges too: then SPEC's backoff, and acceleration again at the new weight
    deltas = DECAY + [2.5] + [0.5, 2.5] + DECAY + [5e-5]
    (its, conv, w, backoffs, _), calls = run(deltas)
    assert backoffs == 1 and w == 0.4 and conv
    assert kinds(calls) == (["reset"] + ["commit"] * 4 + ["extrapolate"] + ["reset", "commit", "reset"]
                            + ["commit"] * 4 + ["extrapolate", "commit"])


def test_nonfinite_after_extrapolation_is_redone_plainly():
    """A NaN delta while accelerated is not raised at once (w_seq = 0: nothing to back off):
    the plain redo decides."""
    (its, conv, w, backoffs, _), calls = run(DECAY + [math.nan, 0.5, 0.4, 5e-5], seq=False)
    assert conv and backoffs == 0 and w == 0.0
    with pytest.raises(prcl.DivergenceError):
        run(DECAY + [math.nan, 0.5, math.nan], seq=False)


# ----------------------------------------------------------------------------------------------
# real runs: the same fixed point, fewer iterations

def fixed_point(S, S_db, S_q, **kw):
    """The float64 fixed point (numpy backend, tol 1e-9)."""
    r = prcl.optimize(S, S_db, S_q, backend="numpy", tol=1e-9, max_iter=5000, **kw, preset="paper")
    assert r.converged
    return r.S


def runs(fn, **kw):
    """(plain result, its final decay rate rho of delta, accelerated result)."""
    trace = []
    plain = fn(progress=lambda it, d, w: trace.append(d), **kw)
    tail = trace[-11:]
    rho = (tail[-1] / tail[0]) ** (1.0 / (len(tail) - 1)) if len(tail) > 1 else 0.0
    return plain, min(rho, 0.999), fn(accelerate=True, **kw)


def check_same(plain, rho, acc, star=None, fewer=True):
    assert plain.converged and acc.converged
    assert plain.w_seq == acc.w_seq and plain.backoffs == acc.backoffs
    assert np.abs(acc.S - plain.S).max() <= max(BOUND, 2 * TOL / (1 - rho))
    if star is not None:
        assert np.abs(acc.S - star).max() <= max(BOUND, TOL / (1 - rho))
        assert np.abs(plain.S - star).max() <= max(BOUND, TOL / (1 - rho))
    if fewer:
        assert acc.iterations < plain.iterations


@pytest.mark.parametrize("M,N,seed", [(37, 53, 0), (61, 47, 1), (20, 24, 6), (2, 31, 3)])
def test_random_problems_same_fixed_point(backend, M, N, seed):
    S, S_db, S_q = random_problem(M, N, seed=seed)
    plain, rho, acc = runs(lambda **kw: prcl.optimize(S, S_db, S_q, backend=backend, **kw, preset="paper"))
    check_same(plain, rho, acc, fixed_point(S, S_db, S_q), fewer=M > 2)   # 2 x 31: 4 iterations


@pytest.mark.parametrize("kw", [dict(seq=False), dict(seq_target="mean"), dict(causal=True),
                                dict(w_excl_db=5.0, w_excl_q=5.0), dict(L=5, w_seq=0.3),
                                dict(normalize=False)])
def test_options_same_fixed_point(cl_handle, kw):
    """Fast problems (11-19 plain iterations) gain nothing and may take a few more."""
    S, S_db, S_q = random_problem(29, 33, seed=4)
    plain, rho, acc = runs(lambda **k: prcl.optimize(S, S_db, S_q, **kw, **k, preset="paper"))
    check_same(plain, rho, acc, fixed_point(S, S_db, S_q, **kw), fewer=False)
    assert acc.iterations <= max(plain.iterations + 6, 1.5 * plain.iterations)


def test_packaged_data_dense(cl_handle):
    """Gardens Point 200 x 200: the slowest packaged case (156 plain iterations, rho ~0.97)."""
    z = load_dataset("gardenspoint_day_right__night_right")
    plain, rho, acc = runs(lambda **kw: prcl.optimize(z["S"], z["S_db"], z["S_q"], **kw, preset="paper"))
    check_same(plain, rho, acc)
    assert acc.iterations <= plain.iterations // 2


def test_descriptor_mode_same_fixed_point(cl_handle):
    """Nordland's descriptors (rank 357: S_hat stored) and random ones (S_hat folded into the
    GEMM, awkward sizes), lowrank against its own plain run and against the dense mode."""
    z = load_dataset("nordland357_spring__winter")
    rng = np.random.default_rng(5)
    for X_db, X_q in ((z["D_db"][:300], z["D_q"][:280]),
                      (rng.standard_normal((67, 19)), rng.standard_normal((59, 19)))):
        plain, rho, acc = runs(lambda **kw: prcl.optimize_descriptors(X_db, X_q, **kw, preset="paper"))
        check_same(plain, rho, acc)
        if X_db.shape[1] < 100:
            dense = prcl.optimize_descriptors(X_db, X_q, accelerate=True, mode="dense", preset="paper")
            assert np.abs(dense.S - acc.S).max() <= max(BOUND, 2 * TOL / (1 - rho))


# ----------------------------------------------------------------------------------------------
# backoffs

def _diverging(M=30, N=30):
    # as tests/test_spec_rules.py: s = (s_hat + w SeqSum) / (1 + w) grows by ~ L w / (1 + w)
    return np.random.default_rng(1).uniform(0.5, 1.0, (M, N))


@pytest.mark.parametrize("w_seq", [0.5, 0.15, 0.11])
def test_backoffs_as_spec(backend, w_seq):
    """0.5: diverges at once; 0.11: delta grows by ~1.15 per update for 8 updates before it
    passes 2, so no iterate is extrapolated (delta never decreased) and the divergence is
    SPEC's own; 0.15: diverges at once, then the acceleration works at the backed-off weight."""
    S = _diverging()
    traces, res = {}, {}
    for acc in (False, True):
        trace = []
        res[acc] = prcl.optimize(S, seq=True, w_seq=w_seq, normalize=False, max_iter=300,
                                 accelerate=acc, backend=backend,
                                 progress=lambda it, d, w, t=trace: t.append((w, d)), preset="paper")
        traces[acc] = trace
    plain, acc = res[False], res[True]
    assert plain.backoffs >= 1
    tail = [d for _, d in traces[False]][-11:]
    check_same(plain, min(0.999, (tail[-1] / tail[0]) ** 0.1), acc, fewer=False)
    # the attempts up to the last backoff are SPEC's, update for update
    first = [x for x in traces[False] if x[0] != plain.w_seq]
    np.testing.assert_allclose([d for _, d in traces[True][:len(first)]], [d for _, d in first],
                               rtol=1e-6)
    assert acc.iterations <= plain.iterations


def test_a_checkpoint_of_the_older_controller_resumes():
    """A checkpoint written before the controller had cycles (``off``, no rho0 / active / updates)
    reads back into a working controller: an active one continues its weights, one that was
    off starts a new cycle instead of failing."""
    from prcl import persist
    c = Chebyshev(rho0=0.8, window=5)
    for d in [1.0, 0.5, 0.25, 0.12]:
        c.next_omega(d)
    old_layout = {k: copy.deepcopy(v) for k, v in vars(c).items()
                  if k not in ("rho0", "active", "updates", "restarts")}
    for off in (False, True):
        arrays = {}
        tree = {"__o__": f"{Chebyshev.__module__}.{Chebyshev.__qualname__}",
                "d": persist.encode(dict(old_layout, off=off), arrays)}
        back = persist.decode(tree, arrays)
        assert isinstance(back, Chebyshev) and back.active is not off and back.updates == 4
        w = back.next_omega(0.06)
        if off:
            assert w == 1.0 and back.deltas == [0.06]        # a new cycle's first plain update
        else:
            assert w == copy.deepcopy(c).next_omega(0.06) > 1.0   # the same weight as before
