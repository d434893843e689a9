"""prcl.memory.host_buffer (the candidate stepper's buffers on page-aligned numpy arrays,
USE_HOST_PTR, on unified devices): what the device reads is the array, a writable buffer never
writes the caller's array, unaligned or strided input is copied to a page boundary, a discrete
device gets None, and a candidate run gives bit for bit the same result with and without them."""
import numpy as np
import pytest

from prcl import memory
from prcl.icm import candidates as cand
from prcl.icm.candidates import split
from prcl.params import Params
from prcl.reference.candidates import resolve_candidates

from test_candidates import unit
from test_candidates_split import lists_with_hubs


def read(handle, buf, n, dtype=np.float32):
    out = np.empty(n, dtype=dtype)
    handle.cl.enqueue_copy(handle.queue, out, buf)
    handle.queue.finish()
    return out


@pytest.mark.parametrize("offset", [0, 1, 3])
def test_the_device_reads_the_array(cl_handle, offset):
    rng = np.random.default_rng(offset)
    a = rng.standard_normal(4099 + offset).astype(np.float32)[offset:]   # unaligned for offset > 0
    backed = memory.host_buffer(cl_handle, a)
    assert backed is not None, "a CPU device takes USE_HOST_PTR"
    buf, host = backed
    assert host.ctypes.data % memory.PAGE == 0
    assert (host.base is None or host is not a) and np.array_equal(host, a)
    np.testing.assert_array_equal(read(cl_handle, buf, a.size), a)


def test_an_aligned_read_only_array_is_used_in_place(cl_handle):
    a = memory._aligned(1000, np.float32)
    a[:] = np.arange(1000)
    buf, host = memory.host_buffer(cl_handle, a)
    assert host is a
    np.testing.assert_array_equal(read(cl_handle, buf, 1000), a)


def test_a_writable_buffer_leaves_the_callers_array_alone(cl_handle):
    a = memory._aligned(257, np.float32)
    a[:] = 1.0
    buf, host = memory.host_buffer(cl_handle, a, writable=True)
    assert host is not a
    cl_handle.cl.enqueue_fill_buffer(cl_handle.queue, buf, np.float32(7), 0, 4 * 257)
    np.testing.assert_array_equal(read(cl_handle, buf, 257), np.full(257, 7, np.float32))
    np.testing.assert_array_equal(a, np.ones(257, np.float32))


def test_scratch_and_empty_inputs(cl_handle):
    buf, host = memory.host_buffer(cl_handle, nfloats=33, writable=True)
    assert host.size == 33 and host.ctypes.data % memory.PAGE == 0
    buf, host = memory.host_buffer(cl_handle, np.zeros(0, np.int32))
    assert host.size == 1 and host.dtype == np.int32 and host[0] == 0


def test_a_discrete_device_gets_none(cl_handle):
    class Discrete:
        unified = False
    assert memory.host_buffer(Discrete(), np.ones(8, np.float32)) is None


@pytest.mark.parametrize("method", ["min", "mul"])
def test_a_candidate_run_is_bit_identical_without_them(cl_handle, monkeypatch, method):
    rng = np.random.default_rng(5)
    M, N, d, K = 61, 47, 19, 9
    Xd, Xq = unit(rng.standard_normal((M, d))), unit(rng.standard_normal((N, d)))
    lists = lists_with_hubs(rng, M, N, K, [(3, 1.0), (7, 0.5)])   # a row in every list
    params = Params(method=method, max_iter=6, tol=0)
    monkeypatch.setattr(split, "SPLIT_MIN", 16)     # the hub rows in chunks (split.py) too
    monkeypatch.setattr(split, "CHUNK", 5)
    out = []
    for flag in (True, False):
        monkeypatch.setattr(memory, "HOST_BUFFERS", flag)
        kind, value = resolve_candidates(lists, M, N)
        prob = cand.build_descriptors(cl_handle, Xd, Xq, kind, value, params, sides="lowrank")
        assert int(prob.q.sizes.max()) > 16
        out.append(cand.run_problem(cl_handle, prob, params))
    a, b = out
    assert a.values.size == K * N and a.iterations == b.iterations == 6
    np.testing.assert_array_equal(a.rows, b.rows)
    np.testing.assert_array_equal(a.values, b.values)
