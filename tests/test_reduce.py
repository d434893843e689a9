"""Kernel-level tests of the dense reducer: every Plan and every path against prcl.reference.

One reducer call on a float32 iterate P gives num / den of the prior and intra-set factors;
s = num / den must equal reference.icm_step(P, ...) without the seq term. The reference decides
the `min` comparisons on the same float32 iterate (converted exactly to float64), so every
node must agree; iterates with many exact ties check that the comparison is strict.
"""
import itertools

import numpy as np
import pytest

import prcl
from prcl import reference
from prcl.errors import InputError
from prcl.icm.update import run_opencl
from prcl.params import make_params
from prcl.icm.reduce import DenseReducer, Plan
from prcl.memory import SLACK_FLOATS, device_matrix, empty_matrix, map_matrix
from prcl.validate import normalized_float32

from conftest import call_reducer, random_problem

TOL_STEP = 2e-5        # one reducer call, float32 vs float64
TOL = 2e-4             # three iterations (the project-wide tolerance)

try:
    import scipy.linalg.blas  # noqa: F401
    HAVE_SCIPY = True
except Exception:
    HAVE_SCIPY = False

# (path, use_scipy, plan); plan None = Plan.for_device
PATHS = [("opencl", None, None),
         ("opencl", None, Plan(vec=4, rows=4, local0=64, panel=False)),   # the GPU plan, on PoCL
         ("opencl", None, Plan(vec=8, rows=8, local0=8, panel=False)),
         ("opencl", None, Plan(vec=8, rows=5, local0=2, panel=True)),
         ("opencl", None, Plan(vec=2, rows=3, local0=1, panel=True)),
         ("opencl", None, Plan(vec=16, rows=16, local0=2, panel=True)),   # the most rows
         ("blas", False, None)]
if HAVE_SCIPY:
    PATHS.append(("blas", True, None))
PATH_IDS = [f"{p}-{'scipy' if s else 'numpy' if s is False else 'cl'}-"
            f"{'default' if pl is None else f'v{pl.vec}r{pl.rows}l{pl.local0}' + 'p' * pl.panel}"
            for p, s, pl in PATHS]

# primes, 1 off the block multiples, M or N < PRCL_VEC, tiny
SIZES = [(37, 53), (31, 33), (65, 63), (17, 129), (7, 5), (3, 40), (40, 3), (2, 2)]
SIDES = {"both": (True, True), "db": (True, False), "q": (False, True)}


def _one_call(handle, S, S_db, S_q, P, params, path, use_scipy, plan):
    """num / den of one reducer call on iterate P (float32), read back to the host."""
    M, N = S.shape
    shat32 = normalized_float32(S, "S", params.normalize)
    red = DenseReducer(handle, M, N, S_db, S_q, params, plan=plan, path=path, use_scipy=use_scipy)
    return call_reducer(handle, red, P, shat32)


def _reference(S, S_db, S_q, P, method):
    D = None if S_db is None else reference.normalize(S_db)
    Q = None if S_q is None else reference.normalize(S_q)
    return reference.icm_step(P.astype(np.float64), reference.normalize(S), D, Q,
                              method=method, seq=False)


def _cases():
    for (M, N), side, method, (k, pth) in itertools.product(SIZES, SIDES, ("mul", "min"),
                                                           enumerate(PATHS)):
        yield pytest.param(M, N, side, method, *pth, id=f"{M}x{N}-{side}-{method}-{PATH_IDS[k]}")


@pytest.mark.parametrize("M,N,side,method,path,use_scipy,plan", list(_cases()))
def test_one_call_matches_reference(cl_handle, M, N, side, method, path, use_scipy, plan):
    db, q = SIDES[side]
    S, S_db, S_q = random_problem(M, N, seed=M * 7919 + N, db=db, q=q)
    rng = np.random.default_rng(M + N)
    P = rng.random((M, N)).astype(np.float32)
    params = make_params(method=method)
    num, den = _one_call(cl_handle, S, S_db, S_q, P, params, path, use_scipy, plan)
    want = _reference(S, S_db, S_q, P, method)
    got = num.astype(np.float64) / den
    err = np.abs(got - want).max()
    assert err < TOL_STEP, f"max abs error {err:.3g}"


@pytest.mark.parametrize("path,use_scipy,plan", PATHS, ids=PATH_IDS)
@pytest.mark.parametrize("M,N", [(29, 41), (8, 9)])
def test_min_ties_are_strict(cl_handle, M, N, path, use_scipy, plan):
    """An iterate of multiples of 1/8 has many exact ties: ties must add nothing."""
    S, S_db, S_q = random_problem(M, N, seed=5)
    rng = np.random.default_rng(9)
    P = (np.round(rng.random((M, N)) * 8) / 8).astype(np.float32)
    params = make_params(method="min")
    num, den = _one_call(cl_handle, S, S_db, S_q, P, params, path, use_scipy, plan)
    want = _reference(S, S_db, S_q, P, "min")
    err = np.abs(num.astype(np.float64) / den - want).max()
    assert err < TOL_STEP, f"max abs error {err:.3g}"
    # and the ties matter: breaking them (half the entries a hair lower) changes the answer
    P64 = P.astype(np.float64)
    half = np.random.default_rng(3).random(P.shape) < 0.5
    nudged = _reference(S, S_db, S_q, np.where(half, np.nextafter(P64, -1.0), P64), "min")
    assert np.abs(nudged - want).max() > 10 * TOL_STEP


@pytest.mark.parametrize("path,use_scipy,plan", PATHS, ids=PATH_IDS)
@pytest.mark.parametrize("method", ["mul", "min"])
def test_three_iterations_each_path(cl_handle, method, path, use_scipy, plan):
    """The whole host loop with each path against the numpy backend (asymmetric S_q too)."""
    M, N = 43, 61
    S, S_db, S_q = random_problem(M, N, seed=21)
    S_q = S_q + 0.3 * np.random.default_rng(2).random((N, N))     # asymmetric: rows are used
    params = make_params(method=method, max_iter=3, tol=0.0)
    shat32 = normalized_float32(S, "S", True)
    res = run_opencl(cl_handle, shat32,
                     lambda: DenseReducer(cl_handle, M, N, S_db, S_q, params, plan=plan,
                                          path=path, use_scipy=use_scipy),
                     params, None, 0.0)
    ref = prcl.optimize(S, S_db, S_q, method=method, max_iter=3, tol=0.0, backend="numpy", preset="paper")
    assert (res.iterations, res.backoffs) == (ref.iterations, ref.backoffs)
    err = np.abs(res.S.astype(np.float64) - ref.S)
    if method == "mul":
        assert err.max() < TOL, f"max abs error {err.max():.3g}"
    else:   # float32 vs float64 iterates may decide a near-tie differently after step 1
        assert np.mean(err > TOL) <= 2e-3, f"{np.mean(err > TOL):.4f} of nodes differ"


def test_path_env_and_errors(cl_handle, monkeypatch):
    S, S_db, S_q = random_problem(9, 11, seed=1)
    params = make_params()
    monkeypatch.setenv("PRCL_REDUCE_PATH", "opencl")
    red = DenseReducer(cl_handle, 9, 11, S_db, S_q, params)
    assert red.path == "opencl"
    red.release()
    monkeypatch.setenv("PRCL_REDUCE_PATH", "blas")
    red = DenseReducer(cl_handle, 9, 11, S_db, S_q, params)
    assert red.path == "blas"
    red.release()
    monkeypatch.setenv("PRCL_REDUCE_PATH", "cuda")
    with pytest.raises(InputError, match="PRCL_REDUCE_PATH"):
        DenseReducer(cl_handle, 9, 11, S_db, S_q, params)
    monkeypatch.delenv("PRCL_REDUCE_PATH")
    with pytest.raises(InputError, match="path must be one of"):
        DenseReducer(cl_handle, 9, 11, S_db, S_q, params, path="gpu")
    with pytest.raises(InputError, match="Plan.vec"):
        DenseReducer(cl_handle, 9, 11, S_db, S_q, params, plan=Plan(vec=3))
    with pytest.raises(InputError, match="constant"):
        DenseReducer(cl_handle, 9, 11, np.ones((9, 9)), S_q, params)


def test_default_path_is_blas_only_for_mul_on_cpu(cl_handle):
    from prcl.icm.reduce import default_path
    assert default_path(cl_handle, "mul") == ("blas" if cl_handle.is_cpu else "opencl")
    assert default_path(cl_handle, "min") == "opencl"


def test_plan_table():
    from prcl.icm.reduce import PLAN_TABLE, lookup_plan
    assert lookup_plan("CPU", "OpenCL 3.0 PoCL 3.1+debian  Linux", 16, "min") == Plan(16, 8, 4, True)
    assert lookup_plan("CPU", "OpenCL 3.0 PoCL 3.0-rc2  Linux", 16, "mul") == Plan(16, 8, 4, True)
    assert lookup_plan("CPU", "OpenCL 3.0 PoCL 3.0-rc2  Linux", 8, "mul") == Plan(8, 3, 8, True)
    assert lookup_plan("CPU", "Intel(R) OpenCL", 16, "mul") == Plan(16, 8, 4, True)
    assert lookup_plan("GPU", "OpenCL 3.0 CUDA 12.4", 4, "min") == Plan(4, 4, 64, False)
    assert lookup_plan("ACC", "", 0, "mul") == Plan(4, 4, 64, False)
    for *_key, plan in PLAN_TABLE:
        assert plan.check() is plan
    # every row decides some lookup: none is shadowed by the rows above it, none repeats what
    # a more general row below it gives (the dead per-version rows the table once had)
    for i, (kind, version, width, method, plan) in enumerate(PLAN_TABLE):
        key = ("ACC" if kind == "*" else kind, "an unlisted driver" if version == "*" else version,
               width, "mul" if method == "*" else method)
        without = PLAN_TABLE[:i] + PLAN_TABLE[i + 1:]
        assert lookup_plan(*key) == plan
        if i < len(PLAN_TABLE) - 1:
            assert lookup_plan(*key, table=without) != plan, f"row {i} changes no lookup"


def test_plan_for_device_is_the_table_row(cl_handle):
    from prcl.icm.reduce import device_kind, lookup_plan
    for method in ("mul", "min"):
        want = lookup_plan(device_kind(cl_handle), cl_handle.device.platform.version,
                           cl_handle.device.native_vector_width_float, method)
        assert Plan.for_device(cl_handle, method) == want


@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("path", ["opencl", "blas"])
@pytest.mark.parametrize("M,N", [(33, 47), (9, 17)])
def test_unaligned_panel_loads(cl_handle, monkeypatch, M, N, method, path):
    """The vloadN fallback of the panel loads (devices whose buffers are not float16-aligned)."""
    import prcl.icm.reduce as reduce_mod
    monkeypatch.setattr(reduce_mod, "panels_aligned", lambda handle, vec: False)
    S, S_db, S_q = random_problem(M, N, seed=M + 3 * N)
    P = np.random.default_rng(N).random((M, N)).astype(np.float32)
    P[:, 1] = P[0, 1]                                          # exact ties in a column ...
    P[2, :] = P[2, 0]                                          # ... and in a row
    params = make_params(method=method)
    num, den = _one_call(cl_handle, S, S_db, S_q, P, params, path, None, Plan(16, 8, 4, True))
    err = np.abs(num.astype(np.float64) / den - _reference(S, S_db, S_q, P, method)).max()
    assert err < TOL_STEP, f"max abs error {err:.3g}"


def test_min_kernels_define_what_the_path_needs(cl_handle):
    """opencl `min` holds W = 1 - D0 for the database side (PRCL_DB_W); the blas path fuses the
    query side's loop sum into its kernel and keeps S_q once (packed), never row-major too."""
    S, S_db, S_q = random_problem(21, 34, seed=4)
    params = make_params(method="min")
    red = DenseReducer(cl_handle, 21, 34, S_db, S_q, params, path="opencl")
    try:
        db = next(side for k, side, *_ in red.sides if k == "db")
        assert db.host is None
        W = np.empty(21 * 21 + SLACK_FLOATS, dtype=np.float32)
        cl_handle.cl.enqueue_copy(cl_handle.queue, W, db.buf)
        D0 = normalized_float32(S_db, "S_db", True)
        np.fill_diagonal(D0, 0.0)
        assert np.array_equal(W[:21 * 21].reshape(21, 21), np.float32(1) - D0)
    finally:
        red.release()
    if not cl_handle.is_cpu:
        return
    red = DenseReducer(cl_handle, 21, 34, S_db, S_q, params, path="blas")
    try:
        sides = {k: side for k, side, *_ in red.sides}
        assert sides["db"].host is not None and sides["q"].host is None
        assert red._host.QT is None and red._host.D0 is not None
    finally:
        red.release()


def test_device_matrix_slack_is_zero(cl_handle):
    A = np.arange(35, dtype=np.float64).reshape(5, 7) - 3.5
    buf = device_matrix(cl_handle, A)
    flat = np.empty(35 + SLACK_FLOATS, dtype=np.float32)
    cl_handle.cl.enqueue_copy(cl_handle.queue, flat, buf)
    buf.release()
    assert np.array_equal(flat[:35], A.reshape(-1).astype(np.float32))
    assert not flat[35:].any()


def test_map_matrix_is_the_buffer(cl_handle):
    buf = empty_matrix(cl_handle, 4, 6)
    v = map_matrix(cl_handle, buf, 4, 6, read=False)
    v[...] = np.arange(24, dtype=np.float32).reshape(4, 6)
    v.base.release(cl_handle.queue)
    out = np.empty((4, 6), dtype=np.float32)
    cl_handle.cl.enqueue_copy(cl_handle.queue, out, buf)
    buf.release()
    assert np.array_equal(out, np.arange(24, dtype=np.float32).reshape(4, 6))


@pytest.mark.parametrize("method", ["mul", "min"])
@pytest.mark.parametrize("path", ["opencl", "blas"])
def test_float32_input_is_borrowed_not_copied(cl_handle, method, path):
    """CPU devices, float32 S: the stepper's S_hat buffer is the caller's array itself and the
    kernels normalise it on the fly; results match the reference, the input is untouched, and a
    reset (as after a backoff) puts P = (S - lo) * scale back exactly."""
    from prcl.icm.dense import opencl_stepper
    if not cl_handle.is_cpu:
        pytest.skip("borrowing S is for CPU devices")
    M, N = 37, 41
    S, S_db, S_q = random_problem(M, N, seed=12)
    S32 = (3.0 * S - 1.0).astype(np.float32)           # not in [0, 1]: the normalisation matters
    keep = S32.copy()
    params = make_params(method=method, max_iter=3, tol=0.0)
    st = opencl_stepper(S32, S_db, S_q, params, None, path=path)
    try:
        assert st.shat_norm is not None and st.shat_norm[0] is S32
        lo, scale = np.float32(S32.min()), np.float32(1.0 / (float(S32.max()) - float(S32.min())))
        st.reset()
        want = (S32 - lo) * scale
        assert np.array_equal(st.read("P"), want)
        assert np.abs(want - reference.normalize(S32.astype(np.float64))).max() < 2e-7
    finally:
        st.close()
    res = prcl.optimize(S32, S_db, S_q, method=method, max_iter=3, tol=0.0, path=path, preset="paper")
    ref = prcl.optimize(S32.astype(np.float64), S_db, S_q, method=method, max_iter=3, tol=0.0,
                        backend="numpy", preset="paper")
    assert np.array_equal(S32, keep)
    err = np.abs(res.S - ref.S)
    if method == "mul":
        assert err.max() < TOL, f"max abs error {err.max():.3g}"
    else:
        assert np.mean(err > TOL) <= 2e-3
    # float64 input: the normalised copy as before
    st = opencl_stepper(S, S_db, S_q, params, None, path=path)
    try:
        assert st.shat_norm is None
    finally:
        st.close()


def test_reducer_normalises_a_borrowed_shat(cl_handle):
    """One reducer call whose S_hat buffer holds the raw S: num uses (S - lo) * scale."""
    M, N = 29, 35
    S, S_db, S_q = random_problem(M, N, seed=8)
    Sraw = (S * 5.0 + 2.0).astype(np.float32)
    lo, hi = float(Sraw.min()), float(Sraw.max())
    P = np.random.default_rng(4).random((M, N)).astype(np.float32)
    for method, path in itertools.product(("mul", "min"), ("opencl", "blas")):
        params = make_params(method=method)
        red = DenseReducer(cl_handle, M, N, S_db, S_q, params, path=path,
                           shat_norm=(lo, 1.0 / (hi - lo)))
        num, den = call_reducer(cl_handle, red, P, Sraw)
        want = _reference(Sraw.astype(np.float64), S_db, S_q, P, method)
        err = np.abs(num.astype(np.float64) / den - want).max()
        assert err < TOL_STEP, f"{method} {path}: max abs error {err:.3g}"


def test_borrowed_shat_is_given_to_the_stepper_constructor(cl_handle):
    """The borrowed S_hat has no slack: the stepper gets shat_norm when it is built (a reset
    before anything else reads S on the host), and refuses a mismatched one."""
    from prcl.icm.update import OpenCLStepper
    from prcl.memory import borrow_matrix
    if not cl_handle.is_cpu:
        pytest.skip("borrowing S is for CPU devices")
    M, N = 13, 19
    S, S_db, S_q = random_problem(M, N, seed=3)
    S32 = (2.0 * S + 1.0).astype(np.float32)
    lo, scale = float(S32.min()), 1.0 / (float(S32.max()) - float(S32.min()))
    params = make_params(method="mul")
    red = DenseReducer(cl_handle, M, N, S_db, S_q, params, shat_norm=(lo, scale))
    buf = borrow_matrix(cl_handle, S32)
    assert buf is not None and buf.size == 4 * M * N          # no slack after the caller's data
    st = OpenCLStepper(cl_handle, buf, red, params, shape=(M, N), shat_norm=(S32, lo, scale))
    try:
        st.reset()                                              # the very first call
        assert np.array_equal(st.read("P"), (S32 - np.float32(lo)) * np.float32(scale))
    finally:
        st.close()
    red = DenseReducer(cl_handle, M, N, S_db, S_q, params)
    try:
        for bad in ((S32[:, :-1], lo, scale), (S32.astype(np.float64), lo, scale)):
            with pytest.raises(InputError, match="shat_norm needs a borrowed S_hat buffer"):
                OpenCLStepper(cl_handle, borrow_matrix(cl_handle, S32), red, params, shape=(M, N),
                              shat_norm=bad)
        with pytest.raises(InputError, match="shat_norm needs a borrowed"):
            OpenCLStepper(cl_handle, S32, red, params, shat_norm=(S32, lo, scale))
        with pytest.raises(InputError, match="less than 13 x 20 floats"):
            OpenCLStepper(cl_handle, borrow_matrix(cl_handle, S32), red, params, shape=(M, N + 1))
    finally:
        red.release()


GUARD_CHILD = r"""
import ctypes, mmap, sys
import numpy as np
import prcl
from prcl.device import get_handle
from prcl.icm.dense import opencl_stepper
from prcl.params import make_params
from prcl.memory import map_matrix, unmap_matrix
from prcl.validate import check_inputs

def skip(why):
    print("SKIP " + why)
    sys.exit(0)

try:
    libc = ctypes.CDLL(None, use_errno=True)
    mprotect = libc.mprotect
except (OSError, AttributeError):
    skip("no mprotect")
PAGE = mmap.PAGESIZE
keep = []

def guarded(M, N):
    # an M x N float32 array that ends exactly where a PROT_NONE page begins
    nbytes = 4 * M * N
    pages = -(-nbytes // PAGE) + 1
    buf = mmap.mmap(-1, pages * PAGE)
    base = ctypes.addressof(ctypes.c_char.from_buffer(buf))
    if mprotect(ctypes.c_void_p(base + (pages - 1) * PAGE), PAGE, 0) != 0:
        skip("mprotect failed")
    keep.append(buf)
    A = np.frombuffer(buf, dtype=np.float32, count=M * N, offset=(pages - 1) * PAGE - nbytes)
    return A.reshape(M, N), base + (pages - 1) * PAGE

if sys.argv[1] == "touch":            # the guard is live: reading one byte past the end faults
    A, end = guarded(5, 7)
    A[:] = 1.0
    print("READ", ctypes.string_at(end, 1), flush=True)
    sys.exit(0)

h = get_handle(None)
if not h.is_cpu:
    skip("borrowing S is for CPU devices")
rng = np.random.default_rng(0)
for M, N in ((37, 53), (33, 16)):
    S, end = guarded(M, N)
    S[:] = 3.0 * rng.random((M, N), dtype=np.float32) - 1.0
    Sdb, Sq = rng.random((M, M)), rng.random((N, N))
    Sdb, Sq = Sdb + Sdb.T, Sq + Sq.T
    params = make_params(method="mul")
    S_, Sdb_, Sq_, _, _ = check_inputs(S, Sdb, Sq)
    st = opencl_stepper(S_, Sdb_, Sq_, params)
    try:
        if st.shat_norm is None or st.shat_norm[0] is not S_:
            skip("S was not borrowed")
        v = map_matrix(h, st.shat, M, N, write=False)
        aliased = v.__array_interface__["data"][0] == S.__array_interface__["data"][0]
        unmap_matrix(h, v)
        if not aliased:
            skip("the driver copied S (the guard page is not behind the device buffer)")
        st.reset()                                 # first: before any step
        st.step(0.5)
        st.reset()
        P = st.read("P")
    finally:
        st.close()
    lo, hi = float(S.min()), float(S.max())
    assert np.array_equal(P, (S - np.float32(lo)) * np.float32(1.0 / (hi - lo)))
    for method in ("mul", "min"):
        for path in ("opencl", "blas"):
            for a, b in ((Sdb, Sq), (Sdb, None), (None, Sq)):
                r = prcl.optimize(S, a, b, method=method, path=path, max_iter=2, tol=0)
                ref = prcl.optimize(np.array(S), a, b, method=method, max_iter=2, tol=0,
                                    backend="numpy")
                err = np.abs(r.S - ref.S)
                bad = err.max() > 2e-4 if method == "mul" else np.mean(err > 2e-4) > 2e-3
                if bad:
                    print(f"MISMATCH {M}x{N} {method} {path} {a is not None} {b is not None} "
                          f"{err.max():.3g}")
                    sys.exit(1)
print("GUARD-OK", flush=True)
"""


def test_borrowed_shat_is_never_read_past_its_end(cl_handle):
    """The caller's S ends exactly at a PROT_NONE page (mmap + mprotect): every path, method
    and side set, reset first, must run without touching it (a read past the end kills the
    child with SIGSEGV). The child also checks that the guard is live and that the device
    buffer really is S (PoCL's USE_HOST_PTR); skipped where mmap / mprotect is unavailable."""
    import os
    import subprocess
    import sys
    if not hasattr(os, "fork") or sys.platform == "win32":
        pytest.skip("needs POSIX mmap / mprotect")
    env = dict(os.environ)
    env["PYTHONWARNINGS"] = "ignore"
    for mode in ("touch", "run"):
        p = subprocess.run([sys.executable, "-c", GUARD_CHILD, mode], capture_output=True,
                           text=True, timeout=600, env=env)
        if "SKIP " in p.stdout:
            pytest.skip(p.stdout.split("SKIP ", 1)[1].strip())
        if mode == "touch":
            assert p.returncode < 0 and "READ" not in p.stdout, (p.returncode, p.stdout)
        else:
            assert p.returncode == 0 and "GUARD-OK" in p.stdout, (p.returncode, p.stdout,
                                                                   p.stderr[-2000:])
