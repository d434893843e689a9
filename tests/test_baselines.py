"""The sequence baselines of SPEC.md section 7 (prcl.baselines) and ICM's enhance= option.

- every OpenCL function against the float64 reference (prcl/reference.py) on awkward sizes,
  ties, constant windows, borders, L = 1, L > M, odd and even R, causal windows;
- hand-derived values for the rules themselves (the reference is checked too);
- Delta from dot products == Delta from descriptors; zero-norm rows give 0;
- the AP of each baseline on the packaged data against the values measured independently by
  the author of issue 10 (both backends);
- ICM with enhance="contrast" / "seqslam": OpenCL vs numpy backend, enhance=None unchanged;
- every bad input is an InputError naming the argument.
"""
import importlib

import numpy as np
import pytest

import prcl
from prcl import baselines, metrics, reference
from prcl.baselines import contrast
from prcl.errors import InputError

from conftest import load_dataset, random_problem

SIZES = [(37, 53), (1, 23), (23, 1), (7, 9), (129, 130), (2, 2), (64, 17)]
TOL = 2e-5            # float32 device vs float64 reference (values are O(1): z-scores, cosines)


def close(got, want, tol=TOL):
    assert got.dtype == np.float32 and got.shape == want.shape
    assert np.all(np.isfinite(got))
    err = np.abs(got.astype(np.float64) - want).max()
    assert err < tol, f"max abs error {err:.3g}"


def descriptors(M, N, d=6, seed=0):
    rng = np.random.default_rng(seed)
    # a smooth walk plus noise, not normalised, with an offset: like real sequences
    walk = np.cumsum(rng.standard_normal((M + N, d)), axis=0) * 0.3 + 2.0
    return walk[:M] + 0.2 * rng.standard_normal((M, d)), walk[::-1][:N] + 0.2 * rng.standard_normal((N, d))


def dots(X_db, X_q):
    return X_db @ X_q.T, X_db @ X_db.T, X_q @ X_q.T


# --- against the reference --------------------------------------------------------------------

TOL_OSEQ = 1e-4      # openseqslam: sums of 11 DD values (up to ~40), float32 on the device


@pytest.mark.parametrize("M,N", SIZES + [(11, 31), (9, 11), (8, 40)])
@pytest.mark.parametrize("L,R,causal,trajectory", [
    (11, 10, False, "centred"), (5, 7, False, "centred"), (1, 10, False, "centred"),
    (11, 1, False, "centred"), (11, 3, True, "centred"), (4, 10, True, "centred"),
    (13, 11, False, "centred"), (11, 10, False, "openseqslam"), (5, 7, False, "openseqslam"),
    (1, 10, False, "openseqslam"), (13, 3, False, "openseqslam")])
def test_seqslam_matches_reference(cl_handle, M, N, L, R, causal, trajectory):
    S = np.random.default_rng(M * 100 + N).random((M, N))
    close(baselines.seqslam(S, L=L, R=R, causal=causal, trajectory=trajectory),
          reference.seqslam(S, L, R, causal, trajectory),
          TOL if trajectory == "centred" else TOL_OSEQ)


@pytest.mark.parametrize("M,N", SIZES)
@pytest.mark.parametrize("L", [11, 1, 4, 40])
def test_diagonal_matches_reference(cl_handle, M, N, L):
    S = np.random.default_rng(M * 100 + N + 1).random((M, N)) * 5 - 2
    close(baselines.diagonal(S, L=L), reference.diagonal(S, L), tol=2e-6)


@pytest.mark.parametrize("M,N", SIZES)
@pytest.mark.parametrize("L", [16, 1, 5, 17, 40])
def test_delta_matches_reference(cl_handle, M, N, L):
    X_db, X_q = descriptors(M, N, seed=M + N)
    S, S_db, S_q = dots(X_db, X_q)
    want = reference.delta(S, S_db, S_q, L)
    close(baselines.delta(S, S_db, S_q, L=L), want)
    close(baselines.delta_descriptors(X_db, X_q, L=L), want)


@pytest.mark.parametrize("M,N", [(37, 53), (7, 9), (129, 130)])
def test_ties_match_reference(cl_handle, M, N):
    """Integer-valued S: ties everywhere, windows that are constant in some columns."""
    S = np.random.default_rng(5).integers(0, 3, (M, N)).astype(np.float64)
    close(baselines.seqslam(S), reference.seqslam(S), TOL_OSEQ)
    close(baselines.seqslam(S, trajectory="centred"), reference.seqslam(S, trajectory="centred"))
    close(baselines.diagonal(S), reference.diagonal(S), tol=2e-6)
    X_db = np.random.default_rng(6).integers(-1, 2, (M, 4)).astype(np.float32)
    X_q = np.random.default_rng(7).integers(-1, 2, (N, 4)).astype(np.float32)
    close(baselines.delta_descriptors(X_db, X_q), reference.delta_descriptors(X_db, X_q))
    close(baselines.delta(*dots(X_db, X_q)), reference.delta(*dots(X_db, X_q)))


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int32])
def test_any_real_dtype_float32_out(cl_handle, dtype):
    S = (np.random.default_rng(2).random((19, 21)) * 100).astype(dtype)
    for f, ref, tol in ((baselines.seqslam, reference.seqslam, TOL_OSEQ),
                        (baselines.diagonal, reference.diagonal, 2e-6)):
        close(f(S), ref(S), tol)
        close(f(S, backend="numpy"), ref(S), 1e-6)


def test_far_from_zero_values_keep_their_precision(cl_handle):
    """S = 1000 + small differences: the z-scores and means see the differences, not the offset."""
    rng = np.random.default_rng(9)
    for S in (1000 + rng.random((31, 40)).astype(np.float32), 1000 + 1e-3 * rng.random((31, 40))):
        close(baselines.seqslam(S), reference.seqslam(S), TOL_OSEQ)
        close(baselines.seqslam(S, trajectory="centred"), reference.seqslam(S, trajectory="centred"))
        close(baselines.diagonal(S), reference.diagonal(S), tol=2e-6)


# --- the rules, by hand ----------------------------------------------------------------------

HAND_S = np.array([[0.0, 0.5], [0.5, 0.5], [1.0, 0.5]])
# D = 1 - S; R = 2 (rows i-1..i+1): column 0 windows [1, .5], [1, .5, 0], [.5, 0] give
# DD = +1/sqrt(2), 0, -1/sqrt(2); column 1 is constant: std 0 -> DD 0. Then DD - min(DD).
HAND_DD = np.array([[np.sqrt(2), 1 / np.sqrt(2)], [1 / np.sqrt(2), 1 / np.sqrt(2)],
                    [0.0, 1 / np.sqrt(2)]])


@pytest.mark.parametrize("R", [2, 3])          # R // 2 = 1 for both
def test_contrast_enhancement_by_hand(backend, R):
    np.testing.assert_allclose(reference.contrast_enhance(HAND_S, R), HAND_DD, atol=1e-12)
    # L = 1: the line is the node itself, seqslam = -DD (both searches: ds = 0)
    for trajectory in ("openseqslam", "centred"):
        got = baselines.seqslam(HAND_S, L=1, R=R, backend=backend, trajectory=trajectory)
        np.testing.assert_allclose(got, -HAND_DD, atol=1e-6)


def test_seqslam_window_is_the_mean_over_the_line(backend):
    """L = 3, one slope-1 line through (1, 1) on a 3 x 3 matrix: samples (0,0), (1,1), (2,2) for
    every slope (o(v, +-1) = +-1 for v in 0.8 .. 1.2)."""
    S = np.array([[0.0, 0.3, 0.9], [0.2, 1.0, 0.4], [0.7, 0.1, 0.6]])
    DD = reference.contrast_enhance(S, 10)
    got = baselines.seqslam(S, L=3, backend=backend, trajectory="centred")
    assert got[1, 1] == pytest.approx(-(DD[0, 0] + DD[1, 1] + DD[2, 2]) / 3, abs=1e-6)
    # border: (0, 0) keeps (0, 0) and (1, 1) only
    assert got[0, 0] == pytest.approx(-(DD[0, 0] + DD[1, 1]) / 2, abs=1e-6)


def test_openseqslam_trajectories_by_hand(backend):
    """L = 3: ds = 2, lines from start row s at queries j - 1, j, j + 1 through rows s + floor(k v):
    v = 0.8, 0.9: s, s, s + 1; v = 1.0 .. 1.2: s, s + 1, s + 2. The SUM of DD, the least over
    the lines that fit, reported at row s + 1; on 4 x 5, queries 1..3 and rows 1..3 are scored
    (row 3: s = 2, only the v = 0.8 line fits); the rest hold the least of -score."""
    S = np.array([[0.0, 0.3, 0.9, 0.5, 0.2], [0.2, 1.0, 0.4, 0.8, 0.6],
                  [0.7, 0.1, 0.6, 0.3, 0.9], [0.4, 0.5, 0.2, 0.7, 0.1]])
    DD = reference.contrast_enhance(S, 10)
    want = np.full((4, 5), np.nan)
    for j in (1, 2, 3):
        for s in (0, 1, 2):
            flat = DD[s, j - 1] + DD[s, j] + DD[s + 1, j + 1]
            lines = [flat] + ([DD[s, j - 1] + DD[s + 1, j] + DD[s + 2, j + 1]] if s + 2 <= 3 else [])
            want[s + 1, j] = -min(lines)
    want[np.isnan(want)] = np.nanmin(want)
    got = baselines.seqslam(S, L=3, backend=backend)
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert got[0, 2] == got.min() and got[3, 4] == got.min()
    # fewer than L queries: nothing scored, all 0
    np.testing.assert_array_equal(baselines.seqslam(S[:, :2], L=3, backend=backend), 0.0)


def test_constant_window_gives_exactly_zero_on_the_device(cl_handle):
    """std 0 -> DD 0 exactly: a column of 0.1 (whose float32 sum does not round back to 0.1 * n)."""
    S = np.random.default_rng(3).random((30, 12)).astype(np.float32)
    S[:, 4] = np.float32(0.1)
    S[10:25, 7] = np.float32(0.3)                  # constant over some windows only
    from prcl.memory import device_matrix
    h = cl_handle
    X = device_matrix(h, S, read_only=False)
    Z = contrast.zscore(h, X, 30, 12)
    try:
        z = contrast.read_matrix(h, Z, 30, 12)
    finally:
        X.release()
        Z.release()
    assert np.all(z[:, 4] == 0.0)
    assert np.all(z[15:20, 7] == 0.0)              # windows 10..25 entirely constant
    assert np.all(z[:, 7][[0, 29]] != 0.0)
    DD = reference.contrast_enhance(S, 10)
    assert np.all(DD[:, 4] == DD[0, 4]) and np.all(DD[15:20, 7] == DD[0, 4])    # 0 - min(DD)


def test_one_row_windows_are_zero(backend):
    S = np.random.default_rng(4).random((1, 23))
    np.testing.assert_array_equal(baselines.seqslam(S, backend=backend), 0.0)
    S = np.random.default_rng(4).random((9, 5))
    np.testing.assert_array_equal(baselines.seqslam(S, R=1, backend=backend), 0.0)   # R // 2 = 0


def test_diagonal_by_hand(backend):
    S = np.arange(16, dtype=np.float64).reshape(4, 4)          # norm(S) = S / 15
    P = S / 15.0
    got = baselines.diagonal(S, L=3, backend=backend)
    assert got[0, 2] == pytest.approx(P[0, 2], abs=1e-7)          # nothing before row 0
    assert got[1, 1] == pytest.approx((P[0, 0] + P[1, 1]) / 2, abs=1e-7)
    assert got[3, 2] == pytest.approx((P[1, 0] + P[2, 1] + P[3, 2]) / 3, abs=1e-7)
    assert got[3, 3] == pytest.approx((P[1, 1] + P[2, 2] + P[3, 3]) / 3, abs=1e-7)
    np.testing.assert_allclose(baselines.diagonal(S, L=1, backend=backend), P, atol=1e-7)


def test_diagonal_and_causal_seqslam_use_no_later_query(backend):
    rng = np.random.default_rng(8)
    S = rng.random((20, 25))
    S[0, 0], S[0, 1] = 0.0, 1.0                     # global min / max fixed
    T = S.copy()
    T[:, 15:] = 0.5 + 0.4 * rng.random((20, 10))   # later queries changed, range kept
    a, b = baselines.diagonal(S, backend=backend), baselines.diagonal(T, backend=backend)
    np.testing.assert_allclose(a[:, :15], b[:, :15], atol=1e-6)
    assert np.abs(a[:, 15:] - b[:, 15:]).max() > 1e-3
    # SeqSLAM's global shift DD - min(DD) sees every entry: causal up to one constant (which
    # moves no entry against another, so no ranking and no AP)
    a, b = (baselines.seqslam(A, causal=True, backend=backend, trajectory="centred")
            for A in (S, T))
    diff = a[:, :15] - b[:, :15]
    np.testing.assert_allclose(diff, diff[0, 0], atol=1e-5)
    assert np.abs(a[:, 15:] - b[:, 15:] - diff[0, 0]).max() > 1e-3


def test_seqslam_centred_uses_later_queries(backend):
    S = np.random.default_rng(8).random((20, 25))
    T = S.copy()
    T[:, 15:] = T[:, 15:][::-1]
    for trajectory in ("centred", "openseqslam"):
        a = baselines.seqslam(S, backend=backend, trajectory=trajectory)
        b = baselines.seqslam(T, backend=backend, trajectory=trajectory)
        assert np.abs(a[:, 10:15] - b[:, 10:15]).max() > 1e-3   # windows reach 5 queries ahead


def test_delta_matrix_is_numpy_convolve_same():
    rng = np.random.default_rng(0)
    for n, L in ((40, 16), (16, 16), (23, 5), (7, 1), (30, 9)):
        x = rng.random(n)
        v = reference.delta_filter(L)
        np.testing.assert_allclose(reference.delta_matrix(n, L) @ x, np.convolve(x, v, "same"), atol=1e-12)
    # L > n: np.convolve's "same" has max(n, L) values; K keeps rows 0..n-1 of SPEC's formula,
    # which are the full convolution from index (L - 1) // 2 on
    for n, L in ((7, 16), (1, 16), (5, 40), (3, 4)):
        x = rng.random(n)
        v = reference.delta_filter(L)
        full = np.convolve(x, v, "full")
        np.testing.assert_allclose(reference.delta_matrix(n, L) @ x, full[(L - 1) // 2:(L - 1) // 2 + n],
                                   atol=1e-12)
    np.testing.assert_array_equal(reference.delta_filter(4), [0.5, 0.5, -0.5, -0.5])
    np.testing.assert_array_equal(reference.delta_filter(5), [0.4, 0.4, -0.4, -0.4, -0.4])


@pytest.mark.parametrize("M,N", [(37, 53), (7, 9), (1, 23), (23, 1)])
def test_delta_from_dot_products_equals_delta_from_descriptors(backend, M, N):
    X_db, X_q = descriptors(M, N, d=5, seed=3)      # not normalised: offset 2, varying norms
    a = baselines.delta(*dots(X_db, X_q), backend=backend)
    b = baselines.delta_descriptors(X_db, X_q, backend=backend)
    np.testing.assert_allclose(a, b, atol=TOL if backend == "opencl" else 1e-6)


def test_delta_L1_is_the_cosine_of_the_descriptors(backend):
    X_db, X_q = descriptors(11, 13, seed=4)
    cos = (X_db / np.linalg.norm(X_db, axis=1, keepdims=True)) @ \
        (X_q / np.linalg.norm(X_q, axis=1, keepdims=True)).T
    np.testing.assert_allclose(baselines.delta_descriptors(X_db, X_q, L=1, backend=backend), cos, atol=1e-6)
    np.testing.assert_allclose(baselines.delta(*dots(X_db, X_q), L=1, backend=backend), cos, atol=1e-5)


def test_delta_is_zero_where_a_norm_is_zero(backend):
    """Rows of Delta whose whole window sees zero descriptors have norm 0: their output is 0."""
    X_db, X_q = descriptors(60, 50, seed=5)
    X_db[10:45] = 0.0                    # rows t with t - 8 .. t + 7 inside 10..44: t = 18 .. 37
    X_q[:20] = 0.0                       # query rows t + 7 <= 19: t <= 12
    for got in (baselines.delta(*dots(X_db, X_q), backend=backend),
                baselines.delta_descriptors(X_db, X_q, backend=backend)):
        assert np.all(np.isfinite(got))
        np.testing.assert_array_equal(got[18:38], 0.0)
        np.testing.assert_array_equal(got[:, :13], 0.0)
        assert np.all(got[:18, 13:] != 0.0) and np.all(got[38:, 13:] != 0.0)


def test_delta_is_scale_free(backend):
    X_db, X_q = descriptors(30, 20, seed=6)
    a = baselines.delta(*dots(X_db, X_q), backend=backend)
    b = baselines.delta(*dots(3.0 * X_db, 0.5 * X_q), backend=backend)
    np.testing.assert_allclose(a, b, atol=1e-5)
    assert np.abs(a).max() <= 1.0 + 1e-5


def offset_descriptors(kind, seed=0):
    """Descriptors whose dot products are large, nearly equal sums (what broke Delta from dot
    products in float32): Nordland's pixel descriptors L2-normalised plus an offset, frames
    that barely change (x0 + 1e-3 noise), and the same with a slow drift."""
    rng = np.random.default_rng(seed)
    if kind.startswith("nordland"):
        d = load_dataset("nordland357_spring__winter")
        X_db, X_q = (np.asarray(d[k], dtype=np.float64) for k in ("D_db", "D_q"))
        X_db, X_q = (X / np.linalg.norm(X, axis=1, keepdims=True) for X in (X_db, X_q))
        off = float(kind.split("+")[1])
        return X_db + off, X_q + off
    x0 = rng.standard_normal(64)
    x0 /= np.linalg.norm(x0)
    M, N = 131, 97
    if kind == "stationary":
        return x0 + 1e-3 * rng.standard_normal((M, 64)), x0 + 1e-3 * rng.standard_normal((N, 64))
    drift = np.linspace(0.0, 1e-2, M)[:, None] * rng.standard_normal(64)
    return (x0 + drift + 1e-4 * rng.standard_normal((M, 64)),
            x0 + drift[::-1][:N] + 1e-4 * rng.standard_normal((N, 64)))


@pytest.mark.parametrize("kind", ["nordland+1", "nordland+10", "stationary", "stationary+drift"])
@pytest.mark.parametrize("L", [16, 15, 40])
def test_delta_keeps_its_precision_for_offset_and_stationary_descriptors(cl_handle, kind, L):
    """Before the row pass and the norms moved to float64 on the host, K S K^T of the float32
    S lost 1.3e-3 (offset 1), 0.14 (offset 10), 1.2e-2 (stationary) and everything
    (stationary with drift: norms rounded to <= 0) against the reference; descriptors lost up
    to 2e-4. Odd L and L > N exercise the exactly added-back row means (K_q 1 != 0)."""
    X_db, X_q = offset_descriptors(kind)
    S, S_db, S_q = dots(X_db, X_q)
    want = reference.delta(S, S_db, S_q, L)
    for got in (baselines.delta(S, S_db, S_q, L=L), baselines.delta_descriptors(X_db, X_q, L=L)):
        close(got, want)
        # no norm rounded to 0 (that zeroes whole rows / columns); a single cosine near 0 may
        # round to exactly 0 in float32 (seen: -1.8e-8 on an AVX2 CPU)
        assert np.all(got[want == 0] == 0) and np.all(got[np.abs(want) > 1e-6] != 0)
    if kind == "stationary+drift":     # the GPU code path (copied upload, one column per item)
        import unittest.mock

        class NotCPU:
            is_cpu = unified = False

            def __getattr__(self, name):
                return getattr(cl_handle, name)

        with unittest.mock.patch.object(importlib.import_module("prcl.baselines.delta"), "_handle", lambda device: NotCPU()):
            close(baselines.delta(S, S_db, S_q, L=L), want)


@pytest.mark.parametrize("n,m", [(1, 3), (7, 5), (16, 4), (17, 6), (40, 3), (101, 2)])
@pytest.mark.parametrize("L", [1, 4, 15, 16, 40])
@pytest.mark.parametrize("block_bytes", [1, 8 * 6 * 5, 1 << 20])     # 1 row, a few, all
def test_delta_rows_and_norms_are_K_in_float64(n, m, L, block_bytes):
    rng = np.random.default_rng(n * 100 + m + L)
    X = 1e3 + rng.standard_normal((n, m))
    K = reference.delta_matrix(n, L)
    want = K @ X / (2.0 / L)
    got, r = baselines.delta_rows(X, L, block_bytes=block_bytes)
    assert r is None and got.dtype == np.float64
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    got, r = baselines.delta_rows(X.astype(np.float32), L, out=np.empty((n, m), np.float32),
                                  centre=True, block_bytes=block_bytes)
    want32 = K @ X.astype(np.float32).astype(np.float64) / (2.0 / L)
    np.testing.assert_allclose(r, want32.mean(axis=1), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(got, want32 - r[:, None], rtol=1e-6, atol=1e-9)   # one rounding
    A = X @ X.T
    np.testing.assert_allclose(baselines.delta_sq_norms(A, L), np.diag(K @ A @ K.T), rtol=1e-9, atol=1e-6)


# --- device building blocks ---------------------------------------------------------------------

@pytest.mark.parametrize("n", [1, 7, 8, 9, 4095, 4097, 100003])
@pytest.mark.parametrize("vec", [None, 1])
def test_minmax_and_affine_on_the_device(cl_handle, monkeypatch, n, vec):
    if vec is not None:                              # the GPU form (strided, one float per item)
        monkeypatch.setattr(contrast, "_vec", lambda h: vec)
    from prcl.memory import device_matrix
    x = np.random.default_rng(n).standard_normal((1, n)).astype(np.float32)
    x[0, n // 2] = -7.5
    buf = device_matrix(cl_handle, x, read_only=False)
    try:
        assert contrast.minmax(cl_handle, buf, n) == (float(x.min()), float(x.max()))
        contrast.affine(cl_handle, buf, n, -7.5, 0.25)
        got = contrast.read_matrix(cl_handle, buf, 1, n)
    finally:
        buf.release()
    np.testing.assert_allclose(got, (x.astype(np.float64) + 7.5) * 0.25, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("M,N", [(37, 53), (7, 9), (23, 1), (3, 30)])
def test_scalar_kernel_forms_match_reference(cl_handle, monkeypatch, M, N):
    """PRCL_VEC = 1 (the GPU build: one column per work-item) on PoCL."""
    monkeypatch.setattr(contrast, "_vec", lambda h: 1)
    S = np.random.default_rng(M + N).random((M, N))
    close(baselines.seqslam(S), reference.seqslam(S), TOL_OSEQ)
    close(baselines.seqslam(S, trajectory="centred"), reference.seqslam(S, trajectory="centred"))
    close(baselines.diagonal(S), reference.diagonal(S), tol=2e-6)
    X_db, X_q = descriptors(M, N, seed=1)
    close(baselines.delta(*dots(X_db, X_q)), reference.delta(*dots(X_db, X_q)))
    close(baselines.delta_descriptors(X_db, X_q), reference.delta_descriptors(X_db, X_q))


@pytest.mark.parametrize("enhance", ["contrast", "seqslam"])
@pytest.mark.parametrize("M,N,causal", [(37, 53, False), (7, 9, True), (129, 130, False), (23, 1, False)])
def test_enhanced_s_hat_matches_reference(cl_handle, enhance, M, N, causal):
    from prcl.memory import device_matrix
    S = np.random.default_rng(M).random((M, N))
    X = device_matrix(cl_handle, S)
    buf = contrast.enhance_buffer(cl_handle, X, M, N, enhance, 11, causal)
    try:
        got = contrast.read_matrix(cl_handle, buf, M, N)
    finally:
        buf.release()
    close(got, reference.enhanced(S, enhance, 11, causal), tol=2e-6)
    assert got.min() == 0.0 and got.max() == pytest.approx(1.0, abs=1e-6)
    if enhance == "seqslam":       # SPEC 7: enhance="seqslam" keeps the centred search
        centred = reference.seqslam(S, 11, 10, causal, "centred")
        close(got, reference.normalize(centred, "x"), tol=2e-6)
        if not causal and N > 10 and M > 8:
            assert np.abs(reference.normalize(reference.seqslam(S), "x") - got).max() > 0.05


# --- ICM with enhance= ----------------------------------------------------------------------------

SIDES = {"both": (True, True), "none": (False, False), "db": (True, False)}


@pytest.mark.parametrize("enhance", ["contrast", "seqslam"])
@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("M,N,side", [(37, 53, "both"), (129, 130, "db"), (7, 9, "none"), (23, 1, "db")])
def test_enhanced_icm_matches_numpy_backend(cl_handle, enhance, method, M, N, side):
    db, q = SIDES[side]
    S, S_db, S_q = random_problem(M, N, seed=M * 7 + N, db=db, q=q)
    kw = dict(method=method, max_iter=3, tol=0, enhance=enhance)
    dev = prcl.optimize(S, S_db, S_q, **kw)
    ref = prcl.optimize(S, S_db, S_q, backend="numpy", **kw)
    assert (dev.iterations, dev.backoffs, dev.w_seq) == (ref.iterations, ref.backoffs, ref.w_seq)
    err = np.abs(dev.S.astype(np.float64) - ref.S)
    if method == "mul":
        assert err.max() < 2e-4
    else:            # the strict comparison may flip on nearly equal values (test_opencl_vs_reference)
        assert np.mean(err > 2e-4) <= 2e-3
    # and it is ICM on the enhanced matrix: the numpy run equals a run on S_hat, no normalisation
    shat = reference.enhanced(S, enhance)
    alt = prcl.optimize(shat, None if S_db is None else reference.normalize(S_db),
                        None if S_q is None else reference.normalize(S_q), backend="numpy",
                        normalize=False, **{k: v for k, v in kw.items() if k != "enhance"})
    np.testing.assert_allclose(ref.S, alt.S, atol=1e-6)


@pytest.mark.parametrize("enhance", ["contrast", "seqslam"])
def test_enhanced_descriptor_mode_matches_dense(cl_handle, enhance):
    rng = np.random.default_rng(12)
    X_db, X_q = rng.standard_normal((40, 16)), rng.standard_normal((45, 16))
    kw = dict(method="mul", max_iter=3, tol=0, enhance=enhance)
    a = prcl.optimize_descriptors(X_db, X_q, **kw)
    b = prcl.optimize_descriptors(X_db, X_q, backend="numpy", **kw)
    assert np.abs(a.S - b.S).max() < 2e-4
    assert a.params["enhance"] == enhance


def test_enhance_none_is_unchanged(backend):
    S, S_db, S_q = random_problem(21, 26, seed=2)
    a = prcl.optimize(S, S_db, S_q, max_iter=4, tol=0, backend=backend)
    b = prcl.optimize(S, S_db, S_q, max_iter=4, tol=0, backend=backend, enhance=None)
    np.testing.assert_array_equal(a.S, b.S)
    c = prcl.optimize(S, S_db, S_q, max_iter=4, tol=0, backend=backend, enhance="contrast")
    assert np.abs(a.S - c.S).max() > 1e-2                     # enhance does something
    want = prcl.optimize(reference.normalize(S), S_db, S_q, max_iter=4, tol=0, backend="numpy")
    np.testing.assert_allclose(a.S, want.S, atol=2e-4)        # None is ICM on norm(S)


def test_enhance_of_a_one_row_matrix_is_a_clear_error(backend):
    S = np.random.default_rng(1).random((1, 12))
    with pytest.raises(InputError, match=r"contrast enhancement .* is constant"):
        prcl.optimize(S, enhance="contrast", backend=backend)


# --- bad input ---------------------------------------------------------------------------------

@pytest.mark.parametrize("call,match", [
    (lambda: baselines.seqslam(np.ones((4, 5))), r"S is constant .*SeqSLAM"),
    (lambda: baselines.diagonal(np.full((4, 5), 2.0)), r"S is constant .*Diagonal"),
    (lambda: baselines.seqslam(np.random.rand(5, 6), L=0), r"L must be >= 1, got 0"),
    (lambda: baselines.seqslam(np.random.rand(5, 6), L=4), r"L must be odd"),
    (lambda: baselines.seqslam(np.random.rand(5, 6), L=2.5), r"L must be an integer"),
    (lambda: baselines.seqslam(np.random.rand(5, 6), R=0), r"R must be >= 1, got 0"),
    (lambda: baselines.seqslam(np.random.rand(5, 6), R=True), r"R must be a number, got True"),
    (lambda: baselines.seqslam(np.random.rand(5, 6), R=2.5), r"R must be an integer, got 2.5"),
    (lambda: baselines.seqslam(np.random.rand(5, 6), trajectory="seqconv"),
     r"trajectory must be one of openseqslam, centred, got 'seqconv'"),
    (lambda: baselines.seqslam(np.random.rand(5, 6), causal=True),
     r"causal=True is for trajectory='centred' only"),
    (lambda: baselines.delta_descriptors(np.random.rand(5, 3), np.random.rand(6, 3), L="16"),
     r"L must be a number, got '16'"),
    (lambda: baselines.diagonal(np.random.rand(5, 6), L=-1), r"L must be >= 1"),
    (lambda: baselines.delta(np.random.rand(5, 6), np.eye(5), np.eye(6), L=0), r"L must be >= 1"),
    (lambda: baselines.delta(np.random.rand(5, 6), np.eye(6), np.eye(6)),
     r"S_db must be M x M = 5 x 5 \(S is 5 x 6\), got 6 x 6"),
    (lambda: baselines.delta(np.random.rand(5, 6), np.eye(5), np.eye(5)),
     r"S_q must be N x N = 6 x 6 \(S is 5 x 6\), got 5 x 5"),
    (lambda: baselines.delta(np.random.rand(5, 6), None, np.eye(6)), r"Delta needs S_db .*S_db not given"),
    (lambda: baselines.delta(np.random.rand(5, 6), np.eye(5), None), r"S_q not given"),
    (lambda: baselines.delta(np.random.rand(5, 6), np.eye(5), np.full((6, 6), np.nan)),
     r"S_q has 36 non-finite values .*at \[0, 0\]"),
    (lambda: baselines.delta_descriptors(np.random.rand(5, 3), np.random.rand(6, 4)),
     r"same descriptor length, got 3 and 4"),
    (lambda: baselines.delta_descriptors(np.random.rand(5, 3), np.full((6, 3), np.inf)), r"X_q has 18 non-finite"),
    (lambda: baselines.seqslam(np.random.rand(5)), r"S must be a 2-D matrix"),
    (lambda: baselines.diagonal(np.zeros((0, 3))), r"S is empty"),
    (lambda: baselines.seqslam(np.ones((3, 3)) * 1j), r"S must hold real numbers"),
    (lambda: baselines.seqslam(np.random.rand(5, 6), backend="cuda"), r"backend must be one of opencl, numpy"),
])
def test_bad_input_is_an_input_error(call, match):
    with pytest.raises(InputError, match=match):
        call()


def test_nan_in_S_names_the_first_index(backend):
    S = np.random.default_rng(0).random((6, 7))
    S[2, 3] = np.nan
    for f in (baselines.seqslam, baselines.diagonal):
        with pytest.raises(InputError, match=r"S has 1 non-finite value .*at \[2, 3\]"):
            f(S, backend=backend)


def test_nan_anywhere_in_S_db_is_an_error(backend):
    """Only S_db's band enters (see the next test), but a NaN anywhere is reported, on both backends."""
    X_db, X_q = descriptors(40, 30, seed=2)
    S, S_db, S_q = dots(X_db, X_q)
    S_db[0, 39] = S_db[39, 0] = np.nan                       # 39 > L - 1 = 15 off the diagonal
    with pytest.raises(InputError, match=r"S_db has 2 non-finite values .*at \[0, 39\]"):
        baselines.delta(S, S_db, S_q, backend=backend)


def test_delta_reads_only_the_band_of_S_db(backend):
    X_db, X_q = descriptors(40, 30, seed=2)
    S, S_db, S_q = dots(X_db, X_q)
    want = baselines.delta(S, S_db, S_q, backend=backend)
    far = np.abs(np.arange(40)[:, None] - np.arange(40)[None, :]) > 15
    S_db[far] = 1e3                                          # beyond L - 1 of the diagonal
    np.testing.assert_allclose(baselines.delta(S, S_db, S_q, backend=backend), want, atol=1e-6)


def test_inputs_are_not_modified(backend):
    X_db, X_q = descriptors(20, 25, seed=1)
    S, S_db, S_q = dots(X_db, X_q)
    copies = [A.copy() for A in (S, S_db, S_q, X_db, X_q)]
    baselines.seqslam(S, backend=backend)
    baselines.diagonal(S, backend=backend)
    baselines.delta(S, S_db, S_q, backend=backend)
    baselines.delta_descriptors(X_db, X_q, backend=backend)
    for A, B in zip((S, S_db, S_q, X_db, X_q), copies):
        np.testing.assert_array_equal(A, B)


# --- the packaged data: issue 10's table ---------------------------------------------------------

# AP measured by the author of issue 10 with float64 implementations of SPEC 7 (independent of
# this code): raw, SeqConv, SeqSLAM (the centred search), Delta, Diagonal.
ISSUE_TABLE = {
    "gardenspoint_day_right__night_right": (0.450, 0.896, 0.661, 0.675, 0.912),
    "gardenspoint_day_left__night_right": (0.102, 0.402, 0.067, 0.280, 0.414),
    "gardenspoint_day_left__day_right": (0.259, 0.629, 0.101, 0.467, 0.613),
    "nordland357_spring__winter": (0.130, 0.792, 0.982, 0.094, 0.834),
}


@pytest.mark.parametrize("name", list(ISSUE_TABLE))
def test_issue_table_is_reproduced(backend, name):
    d = load_dataset(name)
    S = d["S"]
    ap = lambda A: metrics.average_precision(A, d["GThard"], d["GTsoft"])
    got = (ap(S), ap(prcl.seqconv(S, backend=backend)),
           ap(baselines.seqslam(S, backend=backend, trajectory="centred")),
           ap(baselines.delta(S, d["S_db"], d["S_q"], backend=backend)),
           ap(baselines.diagonal(S, backend=backend)))
    np.testing.assert_allclose(got, ISSUE_TABLE[name], atol=0.002)
    if "D_db" in d:          # Nordland's pixel descriptors give the same Delta
        assert ap(baselines.delta_descriptors(d["D_db"], d["D_q"], backend=backend)) == \
            pytest.approx(ISSUE_TABLE[name][3], abs=0.002)


# AP of OpenSeqSLAM itself (the original under Octave), measured by the author of issue 31.
ORIGINAL_SEQSLAM_AP = {"gardenspoint_day_right__night_right": 0.667,
                       "nordland357_spring__winter": 0.612}


@pytest.mark.parametrize("name", list(ORIGINAL_SEQSLAM_AP))
def test_openseqslam_ap_is_the_originals(backend, name):
    d = load_dataset(name)
    got = metrics.average_precision(baselines.seqslam(d["S"], backend=backend), d["GThard"],
                                    d["GTsoft"])
    assert got == pytest.approx(ORIGINAL_SEQSLAM_AP[name], abs=0.002)
