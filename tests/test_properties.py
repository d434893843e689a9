"""Property tests: random shapes 2..80 and awkward value distributions, OpenCL == reference.

mul: 3 whole iterations within 2e-4. min: every step within 2e-4 with the reference deciding the
strict comparisons on the device's own float32 iterate (so ties and near-ties cannot flip).
"""
import numpy as np
from hypothesis import HealthCheck, given, settings, strategies as st

import prcl
from prcl import reference
from prcl.icm.dense import opencl_stepper
from prcl.params import make_params
from prcl.validate import check_inputs

TOL = 2e-4
DISTRIBUTIONS = ["uniform", "ties", "tiny_range", "binary"]


def draw_matrix(rng, shape, dist, symmetric=False):
    if dist == "uniform":
        X = rng.random(shape)
    elif dist == "ties":
        X = np.round(rng.random(shape) * 4) / 4            # five levels: many exact ties
    elif dist == "tiny_range":
        X = 0.7 + 1e-6 * rng.random(shape)                 # normalisation stretches 1e-6 to 1
    else:
        X = (rng.random(shape) < 0.5).astype(np.float64)   # only 0 / 1
    if symmetric:
        X = np.triu(X) + np.triu(X, 1).T
    if X.max() == X.min():                                 # keep it normalisable (diagonal entry)
        X.flat[-1] = X.flat[0] + 1.0
    return X


problems = st.fixed_dictionaries({
    "M": st.integers(2, 80), "N": st.integers(2, 80), "seed": st.integers(0, 2 ** 31),
    "dist": st.sampled_from(DISTRIBUTIONS), "db": st.booleans(), "q": st.booleans(),
    "seq": st.booleans(), "causal": st.booleans(),
})


def build(p):
    rng = np.random.default_rng(p["seed"])
    S = draw_matrix(rng, (p["M"], p["N"]), p["dist"])
    D = draw_matrix(rng, (p["M"], p["M"]), p["dist"], symmetric=True) if p["db"] else None
    Q = draw_matrix(rng, (p["N"], p["N"]), p["dist"], symmetric=True) if p["q"] else None
    return S, D, Q


SETTINGS = settings(max_examples=40, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


@SETTINGS
@given(p=problems)
def test_mul_equals_reference(cl_handle, p):
    S, D, Q = build(p)
    kw = dict(method="mul", seq=p["seq"], causal=p["causal"], max_iter=3, tol=0)
    dev = prcl.optimize(S, D, Q, **kw)
    ref = prcl.optimize(S, D, Q, backend="numpy", **kw)
    assert np.all(np.isfinite(dev.S))
    assert (dev.iterations, dev.backoffs) == (ref.iterations, ref.backoffs)
    assert np.abs(dev.S - ref.S).max() < TOL


@SETTINGS
@given(p=problems)
def test_min_steps_equal_reference(cl_handle, p):
    S, D, Q = build(p)
    params = make_params(method="min", seq=p["seq"], causal=p["causal"])
    S, D, Q, _, _ = check_inputs(S, D, Q)
    st_ = opencl_stepper(S, D, Q, params)
    Dn = reference.normalize(D) if D is not None else None
    Qn = reference.normalize(Q) if Q is not None else None
    S_hat = reference.normalize(S)
    w = params.w_seq if params.seq else 0.0
    try:
        st_.reset()
        for _ in range(3):
            P = st_.read("P").astype(np.float64)
            st_.step(w)
            got = st_.read("S")
            want = reference.icm_step(P, S_hat, Dn, Qn, method="min", w_seq=w, seq=params.seq,
                                      causal=params.causal)
            assert np.all(np.isfinite(got))
            assert np.abs(got - want).max() < TOL
            st_.commit()
    finally:
        st_.close()
