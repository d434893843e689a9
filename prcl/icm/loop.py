"""The ICM host loop (SPEC.md section 4), shared by every stepper: the dense and the
descriptor-mode OpenCL steppers (prcl.icm.update, prcl.icm.lowrank) and the float64 reference
(prcl.reference.icm.ReferenceStepper). Every matrix stays on the device between iterations;
one float (max |S - P|) is read back per iteration."""
from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field

import numpy as np

from .. import interrupt
from ..errors import DivergenceError
from ..params import DIVERGENCE_THRESHOLD, Params, backoff
from .accelerate import Chebyshev

#: The loop's variables a checkpoint holds (prcl/icm/checkpoint.py).
LOOP_STATE = ("w", "iterations", "backoffs", "budget", "delta", "acc")


@dataclass
class Result:
    """What prcl.optimize returns."""
    S: np.ndarray               # float32 M x N, the optimised similarities
    iterations: int             # total iterations run, over all attempts
    converged: bool
    w_seq: float                # final sequence weight after backoffs (0.0 with seq off)
    backoffs: int               # number of divergence backoffs
    delta: float = math.nan     # max |S - P| of the last iteration
    backend: str = ""
    device: str = ""
    seconds: float = 0.0
    params: dict = field(default_factory=dict)
    #: seconds per phase where the stepper keeps them (descriptor mode: GEMMs, square, sort, ...)
    timings: dict = field(default_factory=dict)
    #: what prcl.optimize's defaults chose and why (prcl.auto.Choice; None where the caller
    #: gave the configuration: a Params object or preset="paper")
    choice: object = None

    def __repr__(self):
        return (f"Result(S={self.S.shape[0]}x{self.S.shape[1]}, iterations={self.iterations}, "
                f"converged={self.converged}, w_seq={self.w_seq}, backoffs={self.backoffs}, "
                f"delta={self.delta:.3g}, device={self.device!r})")


def run_icm(stepper, params: Params, progress=None, checkpoint=None):
    """SPEC 4, literally. Returns (iterations, converged, w, backoffs, delta).

    With ``params.on_stall == "backoff"`` a budget that runs out unconverged is treated like
    a divergence (w_seq backed off, the iterate reset to S_hat, the budget restarted), as long
    as the backed-off w_seq stays > 0: a stall never removes the sequence factor (measured on
    the packaged data, benchmarks/on_stall.py: `min` stalled at w_seq 0.1 with AP 0.984 and
    0.998, and fell to AP 0.08 at w_seq 0). The default ``"stop"`` is SPEC 4.

    With ``params.accelerate`` the next iterate is the Chebyshev combination of prcl/accelerate.py
    (stepper.extrapolate) instead of S; delta is still that of the plain update S = F(P) and the
    run stops on SPEC's rule with that S. A divergence while extrapolated iterates were used
    restarts the same w_seq from S_hat with plain steps, so backoffs are decided by SPEC's own
    iterates.

    ``checkpoint`` (a prcl.icm.checkpoint.Checkpoint): the loop's and the stepper's state are
    saved between iterations when it is due and at SIGINT / SIGTERM (which then raise
    prcl.interrupt.Interrupted); with its resume the loop continues from the saved state.
    """
    w = params.w_seq if params.seq else 0.0
    iterations = backoffs = budget = 0
    converged = False
    delta = math.nan
    fresh = (lambda: Chebyshev()) if params.accelerate else (lambda: None)
    acc = fresh()
    saved = checkpoint.restore(stepper) if checkpoint is not None else None
    if saved is None:
        stepper.reset()
    else:
        w, iterations, backoffs, budget, delta, acc = (saved[k] for k in LOOP_STATE)
    with interrupt.deferred() if checkpoint is not None else contextlib.nullcontext():
        while True:
            while budget < params.max_iter:
                if checkpoint is not None:
                    signum = interrupt.pending()
                    if signum is not None or checkpoint.due():
                        checkpoint.save(dict(zip(LOOP_STATE, (w, iterations, backoffs, budget,
                                                              delta, acc))), stepper)
                    if signum is not None:
                        raise interrupt.Interrupted(signum, checkpoint.path)
                delta = stepper.step(w)
                iterations += 1
                budget += 1
                if progress is not None:
                    progress(iterations, delta, w)
                # NaN / inf count as divergence (the kernels turn a non-finite node into delta = inf).
                diverged = not (delta <= DIVERGENCE_THRESHOLD)
                if diverged and acc is not None and acc.extrapolated:
                    acc = None                  # accelerate: this w_seq again, plain, from S_hat
                    stepper.reset()
                    budget = 0
                    continue
                if diverged and w > 0:
                    w = backoff(w)
                    backoffs += 1
                    stepper.reset()
                    budget = 0
                    acc = fresh()
                    continue
                if not math.isfinite(delta):
                    raise DivergenceError(f"the iterate became non-finite at iteration {iterations} "
                                          f"with w_seq = {w} and nothing left to back off; check "
                                          "the inputs (normalize=False needs S_db, S_q in [0, 1])")
                # the last update of a budget is kept as it is (the result is an update, as in SPEC)
                last = delta < params.tol or budget >= params.max_iter
                omega = 1.0 if acc is None or last else acc.next_omega(delta)
                if omega == 1.0:
                    stepper.commit()
                else:
                    stepper.extrapolate(omega)
                if delta < params.tol:
                    converged = True
                    break
            if converged or params.on_stall != "backoff" or backoff(w) <= 0:
                return iterations, converged, w, backoffs, delta
            w = backoff(w)              # stalled: back off as for a divergence, restart
            backoffs += 1
            stepper.reset()
            budget = 0
            acc = fresh()


def run_stepper(stepper, params, progress, backend, device_name, t0, checkpoint=None) -> Result:
    try:
        iterations, converged, w, backoffs, delta = run_icm(stepper, params, progress, checkpoint)
        out = stepper.result()
    finally:
        stepper.close()
    return Result(S=out, iterations=iterations, converged=converged, w_seq=w, backoffs=backoffs,
                  delta=delta, backend=backend, device=device_name,
                  seconds=time.perf_counter() - t0, params=params.as_dict(),
                  timings=dict(getattr(stepper, "timings", None) or {}))
