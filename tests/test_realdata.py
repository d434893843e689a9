"""Real data (Gardens Point Walking day-right vs night-right, packaged): the paper's gains."""
import numpy as np
import pytest

import prcl
from prcl import metrics

from conftest import load_dataset


@pytest.fixture(scope="module")
def gp():
    return load_dataset("gardenspoint_day_right__night_right")


def ap(S, d):
    return metrics.average_precision(S, d["GThard"], d["GTsoft"])


def test_raw_ap_is_the_documented_baseline(gp):
    assert ap(gp["S"], gp) == pytest.approx(0.450, abs=0.002)


@pytest.mark.parametrize("method,floor", [("min", 0.99), ("mul", 0.87)])
def test_icm_with_seq_improves_ap(cl_handle, gp, method, floor):
    r = prcl.optimize(gp["S"], gp["S_db"], gp["S_q"], method=method)
    assert r.converged
    assert ap(r.S, gp) >= floor


def test_mul_matches_reference_on_real_data(cl_handle, gp):
    dev = prcl.optimize(gp["S"], gp["S_db"], gp["S_q"], method="mul", max_iter=20, tol=0)
    ref = prcl.optimize(gp["S"], gp["S_db"], gp["S_q"], method="mul", max_iter=20, tol=0, backend="numpy")
    assert np.abs(dev.S - ref.S).max() < 2e-4


def test_seqconv_alone_improves_ap(cl_handle, gp):
    S = prcl.seqconv(gp["S"])
    assert ap(S, gp) > ap(gp["S"], gp) + 0.2
