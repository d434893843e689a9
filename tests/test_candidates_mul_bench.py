"""benchmarks/candidates_mul.py measures candidate `mul` under several exclusion rules with its
own float64 stepper on the candidates only; its numbers are only worth the stepper's agreement
with the reference (prcl.reference.candidates, masked dense) and with each rule's dense form."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import candidates_mul as cm  # noqa: E402

from prcl.params import resolve  # noqa: E402
from prcl.reference.candidates import masked_step  # noqa: E402


@pytest.mark.parametrize("M,N,K,seed", [(37, 29, 4, 0), (23, 41, 3, 1)])
def test_fast_stepper_matches_dense_float64(M, N, K, seed):
    errs = cm.check_errors(M, N, K, seed)
    assert set(errs) == {"all", "cand", "cand/n", "floor", "min", "run all", "run min"}
    for rule, err in errs.items():
        assert err < 1e-12, (rule, err)


def test_rules_differ_from_spec():
    """The alternatives are other rules: their updates are not SPEC 9's (masked_step)."""
    rng = np.random.default_rng(5)
    A, B = rng.random((31, 31)), rng.random((19, 19))
    S_hat, D, Q, mask = cm.problem(rng.random((31, 19)), A + A.T, B + B.T, 3)
    params = resolve(None, {"method": "mul"})
    want = masked_step(S_hat, S_hat, mask, D, Q, params)
    for rule in ("cand", "cand/n", "local", "floor"):
        st = cm.FastCandidateStepper(S_hat, D, Q, mask, params, rule)
        st.step(params.w_seq)
        assert np.max(np.abs(st.S - want[st.rows, st.cols])) > 1e-3, rule
