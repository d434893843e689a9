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
not known in advance: it starts at RHO0 and is raised when the measured decay of delta over
WINDOW iterations is slower than the Chebyshev rate predicts (the slowest mode lambda then
follows from the measured rate r: lambda = (r^2 + omega - 1) / (omega r), the larger root of
z^2 - omega lambda z + (omega - 1) = 0). If delta stops decreasing altogether (a `min` run
whose near-ties flip), the controller falls back to plain steps.

Nothing here changes what is computed: every iteration still evaluates the plain update
S = F(P) of the current iterate and delta = max |S - P|; the run stops, as in SPEC 4, on the
first delta < tol and returns that S. Only the iterate the next update starts from differs.
prcl.optimize.run_icm owns the loop (and redoes an attempt plainly if it diverges while
accelerated, so SPEC's backoff decisions are taken on SPEC's own iterates).
"""
from __future__ import annotations

import math

#: The first guess of the spectral radius, and its cap.
RHO0 = 0.8
RHO_MAX = 0.99
#: Iterations over which the observed decay rate of delta is measured.
WINDOW = 5
#: The observed rate must exceed the predicted one by this factor before rho is raised.
MARGIN = 1.03


def omega_limit(rho: float) -> float:
    """The stationary Chebyshev weight 2 / (1 + sqrt(1 - rho^2)) (omega_t tends to it)."""
    return 2.0 / (1.0 + math.sqrt(1.0 - rho * rho))


class Chebyshev:
    """The weights omega_t of one attempt (a run, or the part after a reset)."""

    def __init__(self, rho0: float = RHO0, window: int = WINDOW, margin: float = MARGIN,
                 rho_max: float = RHO_MAX):
        self.rho, self.window, self.margin, self.rho_max = rho0, window, margin, rho_max
        self.deltas: list[float] = []
        self.omega = 1.0
        self.since_change = 0
        self.extrapolated = False        # has any iterate of this attempt been extrapolated?
        self.off = False                 # fell back to plain steps
        self.raised: list[tuple[int, float]] = []   # (update number, new rho): for reports

    def next_omega(self, delta: float) -> float:
        """The weight of the next iterate, given delta of the update just made (not the last
        one of the run). 1.0 means the plain step x_{t+1} = F(x_t)."""
        self.deltas.append(delta)
        n = len(self.deltas)
        self.since_change += 1
        if self.off or n == 1:           # the first update of an attempt has no earlier iterate
            self.omega = 1.0
            return 1.0
        if n == 2:
            self.omega = 1.0 / (1.0 - self.rho ** 2 / 2.0)
        else:
            self.omega = 1.0 / (1.0 - self.rho ** 2 * self.omega / 4.0)
        if self.since_change > self.window + 1:
            rate = (delta / self.deltas[-1 - self.window]) ** (1.0 / self.window) \
                if self.deltas[-1 - self.window] > 0 else 0.0
            lim = omega_limit(self.rho)
            if rate >= 1.0:              # no progress over a whole window: plain from here on
                self.off = True
                self.omega = 1.0
                return 1.0
            if rate > math.sqrt(lim - 1.0) * self.margin:
                lam = (rate * rate + lim - 1.0) / (lim * rate)
                self.rho = min(self.rho_max, max(lam, self.rho + 0.01))
                self.omega = omega_limit(self.rho)
                self.since_change = 0
                self.raised.append((n, self.rho))
        self.extrapolated = True
        return self.omega
