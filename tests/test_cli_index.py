"""prcl optimize --candidates K --index exact|ivf|hnsw|auto: candidates and ranges from a
nearest-neighbour index (prcl.ann), SeqConv's best rows of the pool added, the pass-free path
(prcl.icm.indexed)."""
import numpy as np
import pytest
import scipy.sparse

import prcl
from prcl.icm.indexed import add_seqconv_candidates

from conftest import cli_fails, run_cli


@pytest.fixture
def desc(tmp_path):
    rng = np.random.default_rng(7)
    Xd = rng.standard_normal((43, 12)).astype(np.float32)
    Xq = (Xd[5:36] + 0.6 * rng.standard_normal((31, 12))).astype(np.float32)   # a route
    np.save(tmp_path / "db.npy", Xd)
    np.save(tmp_path / "q.npy", Xq)
    return tmp_path, Xd, Xq


@pytest.mark.parametrize("method,seq", [("mul", True), ("min", True), ("mul", False)])
def test_index_exact_equals_the_library_composition(cl_handle, desc, method, seq):
    tmp, Xd, Xq = desc
    out = tmp / "idx.npz"
    args = ["optimize", "--db-desc", tmp / "db.npy", "--q-desc", tmp / "q.npy", "--candidates", 4,
            "--index", "exact", "--method", method, "-o", out] + ([] if seq else ["--no-seq"])
    r = run_cli(*args)
    assert "candidates from the exact index: 31 x" in r.stderr
    lists = prcl.ann.candidate_lists(Xd, Xq, 4, index="exact")
    if seq:
        lists = add_seqconv_candidates(Xd, Xq, lists, 4)
    want = prcl.optimize_descriptors(Xd, Xq, method=method, seq=seq, candidates=lists)
    C = scipy.sparse.load_npz(out).tocsc()
    assert C.shape == (43, 31) and C.nnz == want.nnz
    np.testing.assert_allclose(C.toarray(), want.to_scipy().toarray(), atol=2e-6)
    # every query's index candidates are among the stored ones
    got = [set(C.indices[C.indptr[j]:C.indptr[j + 1]]) for j in range(31)]
    assert all(set(lists.rows[j][lists.rows[j] >= 0]) <= got[j] for j in range(31))


def test_index_exact_ranges_are_the_exact_ones(desc):
    _, Xd, Xq = desc
    lists = prcl.ann.candidate_lists(Xd, Xq, 3, index="exact")
    A = Xd / np.linalg.norm(Xd, axis=1, keepdims=True)
    B = Xq / np.linalg.norm(Xq, axis=1, keepdims=True)
    S, G = A @ B.T, A @ A.T
    np.testing.assert_allclose(lists.s_range, (S.min(), S.max()), atol=1e-5)
    np.testing.assert_allclose(lists.db_range, (G.min(), G.max()), atol=1e-5)


def test_index_usage_errors(desc, tmp_path):
    tmp, _, _ = desc
    d = ["--db-desc", tmp / "db.npy", "--q-desc", tmp / "q.npy"]
    cli_fails(2, "give --candidates K", "optimize", *d, "--index", "exact", "-o", tmp_path / "x.npz")
    assert not (tmp_path / "x.npz").exists()
    np.save(tmp_path / "S.npy", np.random.default_rng(0).random((9, 8)))
    cli_fails(2, "--index searches descriptors", "optimize", tmp_path / "S.npy", "--candidates", 3,
              "--index", "exact", "-o", tmp_path / "y.npz")
    assert not (tmp_path / "y.npz").exists()
    cli_fails(2, "kd", "optimize", *d, "--candidates", 3, "--index", "kd", "-o", tmp_path / "z.npz")


def test_index_checkpoint_resumes_without_searching_again(cl_handle, desc, monkeypatch):
    """--index with --checkpoint FILE keeps the index's lists in FILE.lists; --resume reads
    them (no search) and the checkpoint (no build) and writes the uninterrupted run's result;
    a damaged lists file is a one-line error naming it."""
    import prcl.icm.indexed as indexed
    tmp, Xd, Xq = desc
    ck = tmp / "run.ckpt"
    base = ["optimize", "--db-desc", tmp / "db.npy", "--q-desc", tmp / "q.npy", "--candidates", 4,
            "--index", "exact", "--tol", 1e-6, "--checkpoint", ck, "--checkpoint-every", 0]
    run_cli(*base, "-o", tmp / "ref.npz")
    assert ck.exists() and (tmp / "run.ckpt.lists").exists()

    def never(*a, **k):
        raise AssertionError("searched or built again")
    with monkeypatch.context() as m:
        m.setattr(prcl.ann, "candidate_lists", never)
        m.setattr(indexed, "build_indexed", never)
        run_cli(*base, "--resume", "-o", tmp / "again.npz")
    a, b = scipy.sparse.load_npz(tmp / "ref.npz"), scipy.sparse.load_npz(tmp / "again.npz")
    assert (a != b).nnz == 0
    raw = bytearray((tmp / "run.ckpt.lists").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp / "run.ckpt.lists").write_bytes(bytes(raw))
    cli_fails(1, "the index's lists .*run.ckpt.lists", *base, "--resume", "-o", tmp / "bad.npz")
    assert not (tmp / "bad.npz").exists()
