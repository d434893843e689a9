"""MCN (SPEC.md section 10; prcl.baselines.mcn): the minicolumn network on descriptors.

- the fast network against the plain-loop reference (prcl.reference.mcn), output for output,
  on awkward sizes and small parameter sets, with and without the frozen sparse blocks;
- deterministic for a seed, different for another;
- sLSBH: size, the number of set bits, which bits, ties; the projection's unit columns;
- the learning rules on a tiny network by hand: column creation, bursting and the winner
  choice (fewest connections, previous winner inhibited), connections between winners of
  different columns only, the additional-connection draw, a learned sequence predicted;
  inference creates and learns nothing;
- MCN lifts the AP above the raw similarities on a Nordland crop;
- bad input is an InputError naming the problem.
"""
import importlib

import numpy as np
import pytest

from prcl import baselines
from prcl.errors import InputError
from prcl.eval import metrics

from conftest import load_dataset

mcn_mod = importlib.import_module("prcl.baselines.mcn")
ref = importlib.import_module("prcl.reference.mcn")

SMALL = [dict(n_proj=16, n_cells=4, n_con=8, min_col_activity=0.3, n_col_per_pattern=2,
              k_active=3, p_add_con=0.5),
         dict(n_proj=64, n_cells=8, n_con=20, min_col_activity=0.6, n_col_per_pattern=5,
              k_active=10, p_add_con=0.05),
         dict(n_proj=32, sparsity=0.1, n_cells=3, n_con=5, min_col_activity=0.0,
              n_col_per_pattern=1, k_active=2, p_add_con=1.0)]


def walk(n, d, seed):
    """Descriptor sequences with neighbours alike (a random walk plus noise)."""
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.standard_normal((n, d)), axis=0) * 0.3 + 0.2 * rng.standard_normal((n, d))


def route(M, N, d=12, seed=0):
    """A query run over the database's route: the same walk, new noise."""
    rng = np.random.default_rng(seed)
    base = np.cumsum(rng.standard_normal((max(M, N), d)), axis=0) * 0.3
    return (base[:M] + 0.1 * rng.standard_normal((M, d)),
            base[:N] + 0.1 * rng.standard_normal((N, d)))


# --- fast == reference -----------------------------------------------------------------------

@pytest.mark.parametrize("M,N", [(1, 7), (7, 1), (2, 2), (7, 13), (13, 7), (37, 29)])
@pytest.mark.parametrize("k", range(len(SMALL)))
def test_matches_reference(M, N, k):
    X_db, X_q = route(M, N, seed=M * 100 + N)
    kw = SMALL[k]
    got = baselines.mcn(X_db, X_q, seed=k, **kw)
    want = baselines.mcn(X_db, X_q, seed=k, backend="numpy", **kw)
    assert got.dtype == np.float32 and got.shape == (M, N)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(want, ref.mcn(X_db, X_q, k, ref.MCNParams(**kw)).astype(np.float32))


@pytest.mark.parametrize("block", [1, 5, 64])
def test_frozen_blocks_match_reference(monkeypatch, block):
    """Activities from the sparse (bits x columns) blocks = the gather = the reference."""
    monkeypatch.setattr(mcn_mod, "BLOCK_COLS", block)
    X_db, X_q = route(30, 25, seed=block)
    kw = SMALL[1]
    got = baselines.mcn(X_db, X_q, seed=3, **kw)
    np.testing.assert_array_equal(got, baselines.mcn(X_db, X_q, seed=3, backend="numpy", **kw))
    net = mcn_mod.Network(ref.MCNParams(**kw), np.random.default_rng(0), 128)
    codes = mcn_mod.slsbh(walk(20, 64, 1), ref.MCNParams(**kw))
    for c in codes:
        net.step(c, True)
    assert len(net.blocks) == net.n_cols // block
    want = [sum(1 for i in net.FF[c] if codes[0][i]) for c in range(net.n_cols)]
    assert net.activities(codes[0]).tolist() == want


def test_default_parameters_match_reference():
    X_db, X_q = route(12, 9, d=16, seed=5)
    np.testing.assert_array_equal(baselines.mcn(X_db, X_q, seed=2),
                                  baselines.mcn(X_db, X_q, seed=2, backend="numpy"))


def test_seed_decides_the_output():
    X_db, X_q = route(40, 30, seed=1)
    a = baselines.mcn(X_db, X_q, seed=7, **SMALL[1])
    np.testing.assert_array_equal(a, baselines.mcn(X_db, X_q, seed=7, **SMALL[1]))
    b = baselines.mcn(X_db, X_q, seed=8, **SMALL[1])
    assert not np.array_equal(a, b)
    assert np.all((a >= 0) & (a <= 1))


# --- sLSBH -----------------------------------------------------------------------------------

def test_slsbh_bits():
    p = ref.MCNParams()
    rng = np.random.default_rng(0)
    P = ref.projection_matrix(rng, 10, p.n_proj)
    assert P.shape == (10, 4096)
    np.testing.assert_allclose(np.linalg.norm(P, axis=0), 1.0, rtol=1e-12)
    Y = ref.project(rng.standard_normal((3, 10)), P)
    B = mcn_mod.slsbh(Y, p)
    assert B.shape == (3, 8192) and B.sum(axis=1).tolist() == [2048] * 3      # 25 %
    for r in range(3):
        order = np.argsort(Y[r])
        assert set(np.flatnonzero(B[r, :4096])) == set(order[-1024:])        # the largest
        assert set(np.flatnonzero(B[r, 4096:])) == set(order[:1024])         # the smallest
    np.testing.assert_array_equal(B[:1], ref.slsbh(Y[:1], p))


def test_slsbh_ties_go_to_the_lower_index():
    p = ref.MCNParams(n_proj=6, sparsity=1 / 3)                  # 2 largest, 2 smallest
    Y = np.array([[1.0, 3.0, 3.0, 3.0, 0.0, 0.0]])
    want = [[0, 1, 1, 0, 0, 0] + [0, 0, 0, 0, 1, 1]]
    assert mcn_mod.slsbh(Y, p).astype(int).tolist() == want
    assert ref.slsbh(Y, p).astype(int).tolist() == want
    Y = np.array([[2.0, 1.0, 1.0, 1.0, 1.0, 5.0]])             # the smallest: a 4-way tie
    want = [[1, 0, 0, 0, 0, 1] + [0, 1, 1, 0, 0, 0]]
    assert mcn_mod.slsbh(Y, p).astype(int).tolist() == want
    assert ref.slsbh(Y, p).astype(int).tolist() == want
    # long rows with many ties (a sort that is not stable picks other indices)
    p = ref.MCNParams(n_proj=500, sparsity=0.3)
    Y = np.random.default_rng(2).integers(0, 3, (4, 500)).astype(float)
    np.testing.assert_array_equal(mcn_mod.slsbh(Y, p), ref.slsbh(Y, p))
    lows = np.flatnonzero(ref.slsbh(Y, p)[0, 500:])
    assert lows.tolist() == np.flatnonzero(Y[0] == 0)[:150].tolist()


# --- the learning rules on a tiny network ----------------------------------------------------

TINY = ref.MCNParams(n_proj=4, sparsity=0.25, n_cells=2, n_con=3, min_col_activity=0.5,
                     n_col_per_pattern=2, k_active=2, p_add_con=0.0)


def tiny_steps(p_add_con=0.0):
    """Three learning steps on one code x (bits 0 and 5 set of 8)."""
    params = ref.MCNParams(**{**TINY.__dict__, "p_add_con": p_add_con})
    net = mcn_mod.Network(params, np.random.default_rng(1), 8)
    x = np.zeros(8, dtype=bool)
    x[[0, 5]] = True
    return net, x, [net.step(x, True) for _ in range(3)]


def test_first_step_creates_columns_from_the_code():
    """Step 1: no column exists: n_col_per_pattern = 2 are created, inputs drawn from the set
    bits {0, 5}; both burst (no prediction), each winner one of its 2 cells; nothing to learn
    (no previous winners)."""
    net = mcn_mod.Network(TINY, np.random.default_rng(1), 8)
    x = np.zeros(8, dtype=bool)
    x[[0, 5]] = True
    w1 = net.step(x, True)
    assert net.n_cols == 2 and set(net.FF[:2].ravel()) <= {0, 5}
    assert sorted(w // 2 for w in w1) == [0, 1]                  # one winner per column
    assert not net.conn and not net.keys
    # step 2: both columns score 3/3 > 0.5: active, none created
    net.step(x, True)
    assert net.n_cols == 2


def test_bursting_winner_is_the_other_cell_and_winners_connect_across_columns():
    """Step 2 on the same code: the 2 columns are active (activity 1 > 0.5) and burst again
    (step 1 learned nothing, so nothing is predicted); in each, both cells have 0 connections
    but the previous winner counts n_cells = 2 more: the *other* cell wins, no draw. Learning:
    previous winners a (column 0), b (column 1) x winners a' (column 0), b' (column 1); the
    same-column pairs are skipped: a -> b' and b -> a' are created (new keys, no draw).
    Step 3: a' is predicted (by b), b' (by a): they win without bursting."""
    net, x, (w1, w2, w3) = tiny_steps()
    a, b = sorted(w1.tolist())
    a2, b2 = sorted(w2.tolist())
    assert a2 == (a ^ 1) and b2 == (b ^ 1)                       # cell 0 <-> 1 of the column
    assert net.conn[a] == [b2] and net.conn[b] == [a2]
    assert sorted(w3.tolist()) == [a2, b2]                       # predicted, no burst
    assert net.n_out[a] == net.n_out[b] == 1
    # step 3's pairs a' -> b', b' -> a': keys (column 0, b'), (column 1, a') exist (from a, b):
    # added only by the draw <= p_add_con = 0
    assert a2 not in net.conn and b2 not in net.conn


def test_additional_connection_draw():
    """p_add_con = 1: every draw succeeds, so step 3 adds a' -> b' and b' -> a' although column
    0 (resp. 1) already predicts b' (a')."""
    net, x, (w1, w2, w3) = tiny_steps(p_add_con=1.0)
    a2, b2 = sorted(w2.tolist())
    assert net.conn[a2] == [b2] and net.conn[b2] == [a2]
    # the reference agrees step by step
    r = ref.ReferenceMCN(ref.MCNParams(**{**TINY.__dict__, "p_add_con": 1.0}), np.random.default_rng(1))
    got = [r.step(x.tolist(), True) for _ in range(3)]
    assert got == [set(w1.tolist()), set(w2.tolist()), set(w3.tolist())]


def test_threshold_is_strict_and_inference_creates_nothing():
    net, x, _ = tiny_steps()
    n_cols, keys, conn = net.n_cols, set(net.keys), {k: list(v) for k, v in net.conn.items()}
    # a code hitting exactly half of a column's inputs cannot be built with 3 inputs; set the
    # inputs by hand: column 0 -> bits 0, 1; column 1 -> bits 2, 3 (n_con 3 -> 0, 1, 1 / 2, 3, 3)
    net.FF[0] = [0, 1, 1]
    net.FF[1] = [2, 3, 3]
    y = np.zeros(8, dtype=bool)
    y[[0, 2, 3]] = True                                         # activities 1/3 and 3/3
    assert net.activities(y).tolist() == [1, 3]
    w = net.step(y, False)                                      # inference: the k = 2 columns
    assert sorted({c // 2 for c in w.tolist()}) == [0, 1]
    assert net.n_cols == n_cols and net.keys == keys and net.conn == conn
    net.reset_context()
    net.step(y, True)                                           # learning: 1/3 < 0.5, 1 > 0.5
    assert net.n_cols == n_cols + 1                             # 2 - 1 active: one created
    z = np.zeros(8, dtype=bool)
    z[[0, 1]] = True                                            # column 0: 3/3
    before = net.n_cols
    net.FF[0] = [0, 1, 4]                                       # 2/3 > 0.5: active
    net.FF[1] = [0, 4, 6]                                       # 1/3: not
    net.FF[2] = [0, 1, 4]
    net.reset_context()
    net.step(z, True)
    assert net.n_cols == before                                 # columns 0 and 2 active
    TH = ref.MCNParams(**{**TINY.__dict__, "min_col_activity": 2 / 3})
    net2 = mcn_mod.Network(TH, np.random.default_rng(0), 8)
    net2.step(z, True)
    net2.FF[0] = [0, 1, 4]                                      # exactly 2/3: not > 2/3
    net2.FF[1] = [0, 1, 1]
    net2.reset_context()
    net2.step(z, True)
    assert net2.n_cols == 3                                     # only column 1 active


def test_query_pass_starts_without_context():
    """After the database pass nothing is predicted: the first query's active columns burst;
    in inference a bursting column's winners are its used cells (>= 1 connection)."""
    X_db, X_q = route(15, 4, seed=9)
    params = ref.MCNParams(**SMALL[1])
    rng = np.random.default_rng(0)
    P = ref.projection_matrix(rng, X_db.shape[1], params.n_proj)
    net = mcn_mod.Network(params, rng, 2 * params.n_proj)
    for c in mcn_mod.slsbh(ref.project(X_db, P), params):
        net.step(c, True)
    net.reset_context()
    assert not net.P.any() and net.winners.size == 0
    q = mcn_mod.slsbh(ref.project(X_q, P), params)[0]
    w = net.step(q, False)
    nc = params.n_cells
    used = {c for c in range(net.n_cols * nc) if net.n_out[c] > 0}
    for col in {c // nc for c in w.tolist()}:
        mine = {c for c in w.tolist() if c // nc == col}
        col_used = {c for c in used if c // nc == col}
        assert mine == col_used or (not col_used and len(mine) == 1)


def test_jaccard():
    W_db = [np.array([1, 2, 3]), np.array([4])]
    W_q = [np.array([3, 2, 1]), np.array([3, 4, 5, 6])]
    got = mcn_mod.jaccard(W_db, W_q, 8)
    np.testing.assert_allclose(got, [[1.0, 1 / 6], [0.0, 1 / 4]], rtol=1e-7)
    np.testing.assert_allclose(ref.jaccard([set(w.tolist()) for w in W_db],
                                           [set(w.tolist()) for w in W_q]), got, rtol=1e-7)


def test_mcn_lifts_ap_on_nordland():
    z = load_dataset("nordland357_spring__winter")
    n = 100
    G, Gs = z["GThard"][:n, :n], z["GTsoft"][:n, :n]
    ap = metrics.average_precision(baselines.mcn(z["D_db"][:n], z["D_q"][:n]), G, Gs)
    raw = metrics.average_precision(z["S"][:n, :n], G, Gs)
    assert ap > raw + 0.05, (ap, raw)


# --- bad input -------------------------------------------------------------------------------

def test_bad_inputs():
    X_db, X_q = route(6, 5, d=4)
    with pytest.raises(InputError, match="X_q has descriptors of width 3 but X_db's are 4"):
        baselines.mcn(X_db, X_q[:, :3])
    bad = X_q.copy()
    bad[1, 2] = np.nan
    with pytest.raises(InputError, match=r"X_q has 1 non-finite value.*\[1, 2\]"):
        baselines.mcn(X_db, bad)
    Z = X_db.copy()
    Z[3] = 0.0
    with pytest.raises(InputError, match="X_db row 3 is an all-zero descriptor"):
        baselines.mcn(Z, X_q)
    with pytest.raises(InputError, match="X_db must be a 2-D"):
        baselines.mcn(X_db[0], X_q)
    with pytest.raises(InputError, match="X_q is empty"):
        baselines.mcn(X_db, X_q[:0])
    for kw, msg in [({"seed": -1}, "seed must be an integer >= 0"),
                    ({"seed": 1.5}, "seed must be an integer"),
                    ({"sparsity": 0.6}, "sparsity must be <= 0.5"),
                    ({"sparsity": 0}, "sparsity must be > 0"),
                    ({"min_col_activity": 1.0}, "min_col_activity must be < 1"),
                    ({"p_add_con": 1.5}, "p_add_con must be a probability"),
                    ({"n_cells": 0}, "n_cells must be >= 1"),
                    ({"k_active": 2.5}, "k_active must be an integer"),
                    ({"backend": "cuda"}, "backend must be one of")]:
        with pytest.raises(InputError, match=msg):
            baselines.mcn(X_db, X_q, **kw)


def test_one_image_each_side():
    """M = 1 or N = 1 are valid: one database image learns its columns; one query."""
    X_db, X_q = route(1, 3, seed=2)
    got = baselines.mcn(X_db, X_q, **SMALL[0])
    assert got.shape == (1, 3)
    np.testing.assert_array_equal(got, baselines.mcn(X_db, X_q, backend="numpy", **SMALL[0]))
    got = baselines.mcn(X_q, X_db, **SMALL[0])
    assert got.shape == (3, 1)
