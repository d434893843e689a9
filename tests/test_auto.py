"""Issue 26: the defaults chosen from the data alone (prcl/auto.py), rule by rule."""
import numpy as np
import pytest

import prcl
from prcl import auto
from prcl.errors import InputError

from conftest import random_problem


def problem(M, N, seed=0):
    """float32 S, S_db, S_q (conftest.random_problem's)."""
    return tuple(A.astype(np.float32) for A in random_problem(M, N, seed))


def test_otsu_effectiveness():
    rng = np.random.default_rng(0)
    assert auto.otsu_effectiveness(rng.standard_normal(4000)) == pytest.approx(2 / np.pi, abs=0.03)
    two = np.r_[rng.normal(0, 0.05, 300), rng.normal(1, 0.05, 100)]
    assert auto.otsu_effectiveness(two) > 0.95
    assert auto.otsu_effectiveness(np.ones(50)) == 0.0
    assert auto.otsu_effectiveness([1.0, 2.0, 3.0]) == 0.0          # too few values


def test_choose_calibration():
    rng = np.random.default_rng(1)
    one_group = np.exp(rng.normal(0.2, 0.15, 300))
    assert auto.choose_calibration(one_group)[0] == "max"
    # a detour: a quarter of the queries have no match and a column maximum half as high
    detour = np.r_[np.exp(rng.normal(0.5, 0.05, 225)), np.exp(rng.normal(-0.3, 0.05, 75))]
    how, st = auto.choose_calibration(detour)
    assert how == "none" and st["eta"] >= auto.BIMODAL_ETA and st["ratio"] < auto.BIMODAL_RATIO
    # two groups, but too close to be queries without a match: calibrated
    near = np.r_[np.exp(rng.normal(0.5, 0.02, 225)), np.exp(rng.normal(0.2, 0.02, 75))]
    assert auto.choose_calibration(near)[0] == "max"
    assert auto.choose_calibration(np.zeros(20))[0] == "max"        # nothing positive


def test_bare_call_chooses_and_reports(backend):
    S, A, B = problem(41, 37, seed=2)
    r = prcl.optimize(S, A, B, backend=backend)
    c = r.choice
    assert (c.preset, c.method, c.enhance, c.candidates) == ("auto", "min", None, None)
    assert c.calibrate in ("max", "none") and r.params["calibrate"] == c.calibrate
    assert r.params["method"] == "min" and r.params["enhance"] is None
    assert set(c.reasons) == {"size", "method", "enhance", "calibrate"}
    assert "method=min" in c.line() and "dense" in c.line()
    explicit = prcl.optimize(S, A, B, method="min", enhance=None, calibrate=c.calibrate,
                             candidates=None, backend=backend, preset="paper")
    np.testing.assert_array_equal(r.S, explicit.S)


def test_accelerate_keeps_mul():
    S, A, B = problem(19, 17, seed=10)
    r = prcl.optimize(S, A, B, accelerate=True, backend="numpy")
    assert r.choice.method == "mul" and "accelerate" in r.choice.reasons["method"]


def test_given_fields_are_kept():
    S, A, B = problem(23, 19, seed=3)
    r = prcl.optimize(S, A, B, method="mul", calibrate="none", backend="numpy")
    assert r.choice.method == "mul" and r.choice.calibrate == "none"
    assert r.choice.given == ("method", "calibrate") and "method" not in r.choice.reasons
    assert r.params["method"] == "mul" and r.params["calibrate"] == "none"


def test_paper_preset_is_spec5_literally():
    S, A, B = problem(23, 19, seed=4)
    paper = prcl.optimize(S, A, B, preset="paper", backend="numpy")
    literal = prcl.optimize(S, A, B, prcl.Params(), candidates=None, backend="numpy")
    assert paper.choice is None and literal.choice is None
    assert paper.params == literal.params and paper.params["method"] == "mul"
    assert paper.params["calibrate"] == "none"
    np.testing.assert_array_equal(paper.S, literal.S)
    mine = prcl.optimize(S, A, B, prcl.Params(method="min"), preset="paper", backend="numpy")
    assert mine.params["method"] == "min" and mine.choice is None
    with pytest.raises(InputError, match="preset must be one of auto, paper"):
        prcl.optimize(S, A, B, preset="best")


def test_a_params_object_is_taken_as_it_is():
    S, A, B = problem(17, 13, seed=5)
    r = prcl.optimize(S, A, B, prcl.Params(method="mul"), backend="numpy")
    assert r.choice is None and r.params["method"] == "mul" and r.params["calibrate"] == "none"


def test_candidates_by_size(monkeypatch):
    S, A, B = problem(43, 31, seed=6)
    M, N = S.shape
    monkeypatch.setattr(auto, "DENSE_WORK", M * N * (M + N) - 1)
    r = prcl.optimize(S, A, B, backend="numpy")
    assert hasattr(r, "indptr") and r.K == auto.DEFAULT_K and r.choice.candidates == auto.DEFAULT_K
    assert "size" in r.choice.reasons and ">" in r.choice.reasons["size"]
    dense = prcl.optimize(S, A, B, candidates=None, backend="numpy")
    assert not hasattr(dense, "indptr")
    paper = prcl.optimize(S, A, B, preset="paper", backend="numpy")
    assert not hasattr(paper, "indptr")          # the paper's configuration is dense
    monkeypatch.setattr(auto, "DENSE_WORK", M * N * (M + N))
    assert not hasattr(prcl.optimize(S, A, B, backend="numpy"), "indptr")


def test_descriptors_defaults(monkeypatch, cl_handle):
    rng = np.random.default_rng(7)
    X, Y = rng.standard_normal((29, 8)), rng.standard_normal((23, 8))
    r = prcl.optimize_descriptors(X, Y)
    assert r.choice.method == "min" and r.choice.candidates is None
    monkeypatch.setattr(auto, "DENSE_NODES_DESCRIPTORS", 29 * 23 - 1)
    r = prcl.optimize_descriptors(X, Y)
    assert hasattr(r, "indptr") and r.choice.candidates == auto.DEFAULT_K


def test_bad_candidates_word():
    S, A, B = problem(11, 7)
    with pytest.raises(InputError, match="candidates must be 'auto'"):
        prcl.optimize(S, A, B, candidates="many")


def _gen():
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "gen.py"
    spec = importlib.util.spec_from_file_location("gen", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("kind, want", [("loops", "none"), ("daynight", "max"), ("rowbias", "max")])
def test_the_rule_keeps_a_detour_uncalibrated(kind, want, cl_handle):
    """benchmarks/gen.py's routes: "loops" has a detour (23 % of the queries have no match),
    the others have a match for every query."""
    S, S_db, S_q, hard, soft = _gen().route_inputs(400, 300, kind, 1, 2.0)
    r = prcl.optimize(S, S_db, S_q)
    assert r.choice.calibrate == want, r.choice.line()


def test_split_stats():
    rng = np.random.default_rng(9)
    x = np.r_[np.exp(rng.normal(0.0, 0.05, 200)), np.exp(rng.normal(-1.0, 0.05, 100))]
    st = auto.split_stats(x)
    assert st["eta"] > 0.95 and st["low"] == pytest.approx(1 / 3)
    assert st["ratio"] == pytest.approx(np.exp(-1.0), rel=0.05)
