"""Shared fixtures: the OpenCL device (PoCL on CI), random inputs, the packaged real data."""
import os
import warnings
from pathlib import Path

import numpy as np
import pytest

import prcl
from prcl.device import get_handle
from prcl.errors import DeviceError
from prcl.validate import AsymmetryWarning

DATA = Path(prcl.__file__).resolve().parent / "data"


@pytest.fixture(scope="session")
def cl_handle():
    """The default OpenCL device. On CI (CI=true) a missing device is a failure, not a skip."""
    try:
        return get_handle(None)
    except DeviceError as e:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"CI=true but no OpenCL device is usable: {e}")
        pytest.skip(f"no OpenCL device: {e}")


@pytest.fixture(params=["opencl", "numpy"])
def backend(request):
    """Both backends; the OpenCL one needs (and on CI requires) a device."""
    if request.param == "opencl":
        request.getfixturevalue("cl_handle")
    return request.param


def call_reducer(handle, reducer, P, S_hat):
    """num / den of one reducer call on iterate P (float32), read back to the host."""
    from prcl.memory import device_matrix, empty_matrix
    M, N = P.shape
    bufs = [device_matrix(handle, np.asarray(P, dtype=np.float32)),
            device_matrix(handle, np.asarray(S_hat, dtype=np.float32)),
            empty_matrix(handle, M, N), empty_matrix(handle, M, N)]
    try:
        reducer(*bufs)
        out = []
        for buf in bufs[2:]:
            host = np.empty((M, N), dtype=np.float32)
            handle.cl.enqueue_copy(handle.queue, host, buf)
            out.append(host)
        return out
    finally:
        reducer.release()
        for buf in bufs:
            buf.release()


@pytest.fixture(autouse=True)
def _no_asymmetry_noise():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AsymmetryWarning)
        yield


def sym(A):
    return (A + A.T) / 2.0


def random_problem(M, N, seed=0, db=True, q=True):
    """Random S (M x N) and symmetric S_db / S_q with a few structure-like entries."""
    rng = np.random.default_rng(seed)
    S = rng.random((M, N))
    S_db = sym(rng.random((M, M))) if db else None
    S_q = sym(rng.random((N, N))) if q else None
    if S_db is not None:
        np.fill_diagonal(S_db, 1.0)
    if S_q is not None:
        np.fill_diagonal(S_q, 1.0)
    return S, S_db, S_q


def descriptor_route(M, N, seed):
    """A small route (prcl compare's tests): descriptors along a random walk, the queries noisy
    copies of their matching places; S (M x N) with a noisy true-match diagonal, S_db, S_q as
    dot products of the descriptors, GThard the matches, GTsoft one place either side."""
    rng = np.random.default_rng(seed)
    walk = np.cumsum(rng.standard_normal((M, 8)), axis=0)
    X_db = walk + 0.5 * rng.standard_normal((M, 8))
    match = np.minimum(np.arange(N) * M // N, M - 1)
    X_q = walk[match] + 1.5 * rng.standard_normal((N, 8))
    GT = np.zeros((M, N), dtype=bool)
    GT[match, np.arange(N)] = True
    soft = GT | np.roll(GT, 1, axis=0) | np.roll(GT, -1, axis=0)
    return dict(S=X_db @ X_q.T, S_db=X_db @ X_db.T, S_q=X_q @ X_q.T, GThard=GT, GTsoft=soft,
                D_db=X_db, D_q=X_q)


def load_dataset(name="gardenspoint_day_right__night_right"):
    z = np.load(DATA / f"{name}.npz")
    return {k: z[k] for k in z.files}


# ------------------------------------------------------------------------------ the CLI


def run_cli(*args, ok=True):
    """The prcl command through click's CliRunner (arguments str()-ed); ok: expect exit 0."""
    from click.testing import CliRunner
    from prcl.cli.main import cli
    result = CliRunner().invoke(cli, [str(a) for a in args])
    if ok:
        assert result.exit_code == 0, (result.output, result.exception)
    return result


def cli_fails(code, message, *args):
    """Run, expect exit code `code` and the regex `message` on stderr, and no traceback."""
    import re
    result = run_cli(*args, ok=False)
    assert result.exit_code == code, (result.output, result.exception)
    assert isinstance(result.exception, SystemExit), f"an exception escaped: {result.exception!r}"
    assert "Traceback" not in result.output
    assert re.search(message, result.stderr), result.stderr
    return result
