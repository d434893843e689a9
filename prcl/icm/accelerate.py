"""accelerate=True: fewer synchronous ICM iterations to the same fixed point (SPEC 4's stopping rule).

The plain iteration x_{t+1} = F(x_t) (SPEC 2) converges linearly; its slow modes have
eigenvalues of both signs (the exclusion factors feed back negatively, the loop and seq factors
positively): measured on the packaged and generated inputs, the Jacobian's spectrum spreads over
roughly [-rho, rho] with rho ~ 0.85-0.97. Over-relaxation x + omega (F(x) - x) with omega > 1
then diverges (the negative modes), under-relaxation is slower. The Chebyshev semi-iteration
for a spectrum in [-rho, rho] needs one earlier iterate and no other history:

    x_{t+1} = omega_t F(x_t) + (1 - omega_t) x_{t-1},
    omega_1 = 1, omega_2 = 1 / (1 - rho^2 / 2), omega_{t+1} = 1 / (1 - rho^2 omega_t / 4)

(asymptotic rate rho / (1 + sqrt(1 - rho^2)) instead of rho: 0.58 instead of 0.87). rho is
not known in advance. The first WARMUP updates are plain (and all further ones while delta grows);
rho starts at the two-step decay rate of delta over the last of them plus RHO_BIAS (the early decay is faster than the asymptotic
one), clamped to [RHO_MIN, RHO_MAX], and is raised whenever the measured decay of delta over
WINDOW updates is slower than the Chebyshev rate sqrt(omega - 1) predicts: the slowest mode
lambda then follows from the measured rate r, lambda = (r^2 + omega - 1) / (omega r), the larger
root of z^2 - omega lambda z + (omega - 1) = 0. If delta stops decreasing altogether over a
window, the controller takes plain steps and starts a new cycle (warm-up, a measured rho) once
delta decreases again. That matters on large candidate `mul` problems: their delta sits on a
plateau for hundreds of updates (candidate nodes grow far above 1 and compete slowly), then
decays at ~0.999 per update; a controller that stayed plain after the plateau gained nothing
there (3,388 -> 3,236 updates at 3 x 10^4, benchmarks/mul_convergence.py); with the new cycles
and RHO_MAX 0.9995 for that tail: 557 (10^4: 487 -> 90, 10^5: 1,483 -> 197; docs/candidates.md).

Measured (iterations plain -> accelerated, tol 1e-4, mul): Gardens Point 156 -> 36, 79 -> 28,
50 -> 23, Nordland 357 43 -> 19, generated route descriptors 1200^2 35 -> 18, random problems
23-39 -> 14-20; problems that converge plainly in 11-19 iterations take 8-23 (no gain there).

Nothing here changes what is computed: every iteration still evaluates the plain update
S = F(P) of the current iterate and delta = max |S - P|; the run stops, as in SPEC 4, on the
first delta < tol and returns that S. Only the iterate the next update starts from differs.
prcl.optimize.run_icm owns the loop (and redoes an attempt plainly if it diverges while
accelerated, so SPEC's backoff decisions are taken on SPEC's own iterates).

"The same result" holds where the plain run converges within max_iter: both results are then
within tol / (1 - rho) of the fixed point (tests/test_accelerate.py). Where the plain run runs
out of budget, the accelerated one may converge instead (and, with on_stall="backoff", keep a
w_seq that the plain run would have backed off).
"""
from __future__ import annotations

import math

#: Plain updates before the first extrapolation, and the bias added to their measured rate.
WARMUP = 4
RHO_BIAS = 0.15
RHO_MIN, RHO_MAX = 0.3, 0.9995
RHO_START_MAX = 0.95
#: Updates over which the observed decay rate of delta is measured.
WINDOW = 5
#: The observed rate must exceed the predicted one by this factor before rho is raised.
MARGIN = 1.03


def omega_limit(rho: float) -> float:
    """The stationary Chebyshev weight 2 / (1 + sqrt(1 - rho^2)) (omega_t tends to it)."""
    return 2.0 / (1.0 + math.sqrt(1.0 - rho * rho))


class Chebyshev:
    """The weights omega_t of one attempt (a run, or the part after a reset)."""

    def __init__(self, rho0: float | None = None, window: int = WINDOW, margin: float = MARGIN,
                 warmup: int = WARMUP):
        """rho0: a fixed start (no warm-up) instead of the measured one."""
        self.rho0 = rho0
        self.window, self.margin = window, margin
        self.warmup = 1 if rho0 is not None else max(2, warmup)   # plain updates first
        self.extrapolated = False        # has any iterate of this attempt been extrapolated?
        self.restarts = 0                # stalls after which the weights started again
        self.raised: list[tuple[int, float]] = []   # (update number, new rho): for reports
        self.updates = 0                 # updates seen in this attempt (every cycle)
        self._cycle()

    def _cycle(self):
        """A fresh cycle of weights: plain updates first, then omega_1 = 1, omega_2, ..."""
        self.rho = self.rho0
        self.deltas: list[float] = []
        self.omega = 1.0
        self.since_change = 0
        self.active = False              # has this cycle extrapolated yet?

    def restore_state(self, state: dict):
        """From a checkpoint (prcl.persist), also one written before cycles existed: its
        controller had ``off`` (plain for good) and no rho0 / active / updates / restarts."""
        self.__dict__.update(state)
        if "active" in state:
            return
        off = self.__dict__.pop("off", False)
        self.rho0, self.restarts, self.updates = None, 0, len(self.deltas)
        self.active = self.extrapolated and not off
        if off:
            self._cycle()

    def next_omega(self, delta: float) -> float:
        """The weight of the next iterate, given delta of the update just made (not the last
        one of the run). 1.0 means the plain step x_{t+1} = F(x_t)."""
        self.deltas.append(delta)
        self.updates += 1
        n = len(self.deltas)
        self.since_change += 1
        if n <= self.warmup:
            return 1.0
        if not self.active:              # the first extrapolated iterate, once delta decreases
            d = self.deltas
            rate = math.sqrt(d[-1] / d[-3]) if n >= 3 and d[-3] > 0 else d[-1] / max(d[-2], 1e-300)
            if not rate < 1.0:           # growing (a divergence to come, or a transient): plain
                return 1.0
            if self.rho is None:
                self.rho = min(RHO_START_MAX, max(RHO_MIN, rate + RHO_BIAS))
            self.omega = 1.0 / (1.0 - self.rho ** 2 / 2.0)
            self.since_change = 0
        else:
            self.omega = 1.0 / (1.0 - self.rho ** 2 * self.omega / 4.0)
        if self.since_change > self.window:
            old = self.deltas[-1 - self.window]
            rate = (delta / old) ** (1.0 / self.window) if old > 0 else 0.0
            lim = omega_limit(self.rho)
            if rate >= 1.0:              # no progress over a whole window: plain steps, then
                self.restarts += 1       # a new cycle once delta decreases again
                self._cycle()
                return 1.0
            if rate > math.sqrt(lim - 1.0) * self.margin:
                lam = (rate * rate + lim - 1.0) / (lim * rate)
                self.rho = min(RHO_MAX, max(lam, self.rho + 0.01))
                self.omega = omega_limit(self.rho)
                self.since_change = 0
                self.raised.append((self.updates, self.rho))
        self.extrapolated = self.active = True
        return self.omega
