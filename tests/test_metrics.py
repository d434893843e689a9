"""The authors' createPR metric (SPEC 6) on hand-computed cases."""
import numpy as np
import pytest

from prcl import metrics
from prcl.errors import InputError


def test_curve_shape_and_start():
    rng = np.random.default_rng(0)
    S = rng.random((7, 9))
    GT = np.eye(7, 9, dtype=bool)
    P, R = metrics.pr_curve(S, GT)
    assert P.shape == R.shape == (101,)             # (0, 1) start + 100 thresholds
    assert (R[0], P[0]) == (0.0, 1.0)
    assert R[-1] == 1.0                              # last threshold = min S: everything counts
    assert P[-1] == pytest.approx(GT.sum() / GT.size)
    assert np.all(np.diff(R) >= 0)


def test_perfect_ranking_has_ap_one():
    S = np.array([[0.9, 0.1], [0.2, 0.8]])
    GT = np.eye(2, dtype=bool)
    assert metrics.average_precision(S, GT) == pytest.approx(1.0)
    assert metrics.recall_at_100_precision(S, GT) == 1.0
    assert metrics.recall_at_k(S, GT, 1) == 1.0


def test_false_positive_on_top_hand_computed():
    # the best score 0.9 is a false positive. Curve points (R, P): (0, 1) start, (0, 0) while
    # t > 0.8, (0.5, 0.5) for 0.5 < t <= 0.8, (1, 2/3) for 0.2 < t <= 0.5, (1, 0.5) at t = 0.2.
    # Trapezoids: 0.5 * (0 + 0.5) / 2 + 0.5 * (0.5 + 2/3) / 2 = 0.125 + 0.291666...
    S = np.array([[0.5, 0.9], [0.2, 0.8]])
    GT = np.eye(2, dtype=bool)
    assert metrics.average_precision(S, GT) == pytest.approx(0.125 + 0.5 * (0.5 + 2 / 3) / 2)
    assert metrics.recall_at_100_precision(S, GT) == 0.0
    # recall@1: query 0 -> best db 0 (0.5 > 0.2): hit; query 1 -> best db 1 (0.8 < 0.9 is db 0): miss
    assert metrics.recall_at_k(S, GT, 1) == 0.5
    assert metrics.recall_at_k(S, GT, 2) == 1.0


def test_gtsoft_entries_are_masked_to_min():
    # (0, 1) scores highest but is only a soft match: it is set to min(S) and no longer a FP on top
    S = np.array([[0.5, 0.9], [0.2, 0.8]])
    GT = np.eye(2, dtype=bool)
    soft = GT.copy()
    soft[0, 1] = True
    # masked S = [[0.5, 0.2], [0.2, 0.8]]: thresholds 0.8 .. 0.2: (0.5, 1), (1, 1), then at
    # t = 0.2 everything counts: (1, 0.5). AP = 0.5 * 1 + 0.5 * 1 = 1
    assert metrics.average_precision(S, GT, soft) == pytest.approx(1.0)
    assert metrics.average_precision(S, GT) < 0.5
    assert metrics.recall_at_100_precision(S, GT, soft) == 1.0


def test_trapezoid_in_curve_order_against_independent_transcription():
    rng = np.random.default_rng(3)
    S = rng.random((20, 15))
    GT = rng.random((20, 15)) < 0.1
    soft = GT | (rng.random((20, 15)) < 0.1)
    # createPR as published (VPR_Tutorial), transcribed independently
    Sm = S.copy()
    Sm[soft & ~GT] = Sm.min()
    P, R = [1.0], [0.0]
    for t in np.linspace(Sm.max(), Sm.min(), 100):
        B = Sm >= t
        tp, fn, fp = (GT & B).sum(), (GT & ~B).sum(), (~GT & B).sum()
        P.append(tp / (tp + fp))
        R.append(tp / (tp + fn))
    ap = sum((R[i + 1] - R[i]) * (P[i + 1] + P[i]) / 2 for i in range(100))
    assert metrics.average_precision(S, GT, soft) == pytest.approx(ap, abs=1e-12)
    gotP, gotR = metrics.pr_curve(S, GT, soft)
    np.testing.assert_allclose(gotP, P)
    np.testing.assert_allclose(gotR, R)


def test_recall_at_k_skips_queries_without_match():
    S = np.array([[0.9, 0.1, 0.3], [0.2, 0.8, 0.4]])
    GT = np.array([[True, False, False], [False, True, False]])     # query 2 has no match
    assert metrics.recall_at_k(S, GT, 1) == 1.0


def test_recall_at_k_ties_break_to_lower_index():
    S = np.array([[0.5], [0.5]])
    assert metrics.recall_at_k(S, np.array([[True], [False]]), 1) == 1.0
    assert metrics.recall_at_k(S, np.array([[False], [True]]), 1) == 0.0


@pytest.mark.parametrize("bad,match", [
    (dict(GThard=np.zeros((2, 2), bool)), "no true match"),
    (dict(GThard=np.eye(3, dtype=bool)), "shape"),
    (dict(GThard=np.full((2, 2), 0.5)), "boolean"),
    (dict(GTsoft=np.eye(3, dtype=bool)), "GTsoft must have the shape"),
])
def test_bad_ground_truth(bad, match):
    kw = dict(S=np.array([[0.9, 0.1], [0.2, 0.8]]), GThard=np.eye(2, dtype=bool))
    kw.update(bad)
    with pytest.raises(InputError, match=match):
        metrics.average_precision(**kw)


def test_bad_k():
    with pytest.raises(InputError, match="k must be a positive integer"):
        metrics.recall_at_k(np.eye(2), np.eye(2, dtype=bool), 0)
