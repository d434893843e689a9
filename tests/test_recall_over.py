"""metrics.recall_at_k(over=...): 'matched' (SPEC 6, the default) and 'all' (VPR-methods-evaluation)."""
import numpy as np
import pytest

from prcl.errors import InputError
from prcl.eval import metrics


def vpr_methods_evaluation_recalls(S, GT, recall_values):
    """gmberton/VPR-methods-evaluation main.py's loop: predictions = the best rows of each query,
    recalls divided by all queries (in [0, 1] here, not percent)."""
    predictions = np.argsort(-S, axis=0, kind="stable").T[:, :max(recall_values)]
    positives_per_query = [np.flatnonzero(GT[:, j]) for j in range(S.shape[1])]
    recalls = np.zeros(len(recall_values))
    for query_index, preds in enumerate(predictions):
        for i, n in enumerate(recall_values):
            if np.any(np.isin(preds[:n], positives_per_query[query_index])):
                recalls[i:] += 1
                break
    return recalls / S.shape[1]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_over_all_equals_vpr_methods_evaluation(seed):
    rng = np.random.default_rng(seed)
    S = rng.random((40, 25))
    GT = rng.random((40, 25)) < 0.05
    GT[:, :5] = False                                   # five queries without any match
    GT[0, 5] = True                                     # and at least one match
    ks = [1, 5, 10, 20]
    ref = vpr_methods_evaluation_recalls(S, GT, ks)
    got = [metrics.recall_at_k(S, GT, k, over="all") for k in ks]
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-15)
    matched = [metrics.recall_at_k(S, GT, k) for k in ks]
    n_matched = int(GT.any(axis=0).sum())
    np.testing.assert_allclose(np.array(matched) * n_matched / 25, got, atol=1e-15)
    assert matched == [metrics.recall_at_k(S, GT, k, over="matched") for k in ks]


def test_over_small_example():
    S = np.array([[0.9, 0.1, 0.5], [0.1, 0.9, 0.4]])
    GT = np.array([[True, True, False], [False, False, False]])    # query 2 has no match
    assert metrics.recall_at_k(S, GT, 1) == 0.5                    # 1 of the 2 matched
    assert metrics.recall_at_k(S, GT, 1, over="all") == pytest.approx(1 / 3)
    assert metrics.recall_at_k(S, GT, 2, over="all") == pytest.approx(2 / 3)


def test_over_bad():
    with pytest.raises(InputError, match="over must be one of matched, all, got 'every'"):
        metrics.recall_at_k(np.eye(2), np.eye(2, dtype=bool), 1, over="every")
