"""Device limits, build failures, determinism, interrupts."""
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import prcl
from prcl.errors import BuildError, DeviceMemoryError
from prcl.icm.reduce import DenseReducer
from prcl.memory import check_memory

from conftest import random_problem

ROOT = Path(__file__).resolve().parents[1]


def fake_handle(global_mem, max_alloc, is_cpu=False):
    dev = SimpleNamespace(name="FakeDev", global_mem_size=global_mem, max_mem_alloc_size=max_alloc)
    limits = SimpleNamespace(global_mem=global_mem, max_alloc=max_alloc, emulated=())
    return SimpleNamespace(device=dev, is_cpu=is_cpu, unified=is_cpu, limits=limits)


def test_memory_estimate_fails_up_front_with_sizes():
    M = N = 10000
    need = DenseReducer.nbytes(M, N, True, True)
    h = fake_handle(global_mem=2 * 2 ** 30, max_alloc=2 ** 30)
    with pytest.raises(DeviceMemoryError, match=r"10000 x 10000 run needs .* GiB of device memory but FakeDev has 2.00 GiB"):
        check_memory(h, M, N, need, largest_side=M * M, host_available=64 * 2 ** 30)
    h = fake_handle(global_mem=64 * 2 ** 30, max_alloc=2 ** 28)
    with pytest.raises(DeviceMemoryError, match=r"single buffers of 0.37 GiB but FakeDev allows at most 0.25 GiB"):
        check_memory(h, M, N, need, largest_side=M * M, host_available=64 * 2 ** 30)


def test_cpu_device_buffers_count_against_host_memory():
    M = N = 10000
    need = DenseReducer.nbytes(M, N, True, True)
    h = fake_handle(global_mem=64 * 2 ** 30, max_alloc=16 * 2 ** 30, is_cpu=True)
    with pytest.raises(DeviceMemoryError, match=r"needs .* GiB of host memory .* but only 1.00 GiB is available"):
        check_memory(h, M, N, need, largest_side=M * M, host_available=2 ** 30)
    total = check_memory(h, M, N, need, largest_side=M * M, host_available=64 * 2 ** 30)
    # 5 M x N iterate buffers + S_db + S_q, float32
    assert total >= 4 * (5 * M * N + M * M + N * N)


def test_memory_error_reaches_the_caller(cl_handle, monkeypatch):
    monkeypatch.setattr(prcl.memory, "available_host_memory", lambda: 1024)
    S, D, Q = random_problem(50, 60)
    if cl_handle.is_cpu:
        with pytest.raises(DeviceMemoryError, match="host memory"):
            prcl.optimize(S, D, Q)


def test_build_failure_reports_log_options_and_source(cl_handle):
    # update.cl without the line geometry (-DPRCL_SEQ_*, seqlines.h) does not compile
    with pytest.raises(BuildError) as info:
        cl_handle.program(["update.cl"], {"PRCL_HAS_SUMS": 1, "PRCL_TEST_MARK": 42})
    msg = str(info.value)
    assert "options: " in msg and "-DPRCL_TEST_MARK=42" in msg
    assert "PRCL_SEQ_SLOPES" in msg                                # the compiler's log
    saved = Path(msg.split("source saved to: ")[1].splitlines()[0])
    assert saved.is_file() and "prcl_update" in saved.read_text()


def test_programs_are_built_once_per_context(cl_handle):
    from prcl.seqlines import seq_defines
    defines = seq_defines(11, mean=True, causal=False)
    assert cl_handle.program(["seqconv.cl"], defines) is cl_handle.program(["seqconv.cl"], dict(defines))


@pytest.mark.parametrize("method", ["mul", "min"])
def test_bit_identical_across_runs(cl_handle, method):
    S, D, Q = random_problem(77, 91, seed=2)
    a = prcl.optimize(S, D, Q, method=method, max_iter=15, tol=0)
    b = prcl.optimize(S, D, Q, method=method, max_iter=15, tol=0)
    assert a.S.tobytes() == b.S.tobytes()


DETERMINISM = r"""
import sys, hashlib, numpy as np, prcl
sys.path.insert(0, sys.argv[1])
from conftest import random_problem
S, D, Q = random_problem(77, 91, seed=2)
r = prcl.optimize(S, D, Q, method="min", max_iter=15, tol=0)
print(hashlib.sha256(r.S.tobytes()).hexdigest())
"""


def test_bit_identical_across_processes(cl_handle):
    tests_dir = str(Path(__file__).resolve().parent)
    outs = [subprocess.run([sys.executable, "-c", DETERMINISM, tests_dir], capture_output=True,
                           text=True, check=True).stdout.strip() for _ in range(2)]
    assert outs[0] == outs[1] and len(outs[0]) == 64
    S, D, Q = random_problem(77, 91, seed=2)
    import hashlib
    here = prcl.optimize(S, D, Q, method="min", max_iter=15, tol=0)
    assert hashlib.sha256(here.S.tobytes()).hexdigest() == outs[0]


def test_keyboard_interrupt_releases_device_buffers(cl_handle, monkeypatch):
    cl = cl_handle.cl
    live, allocated = {}, []

    class TrackedBuffer(cl.Buffer):        # every device buffer prcl allocates, until released
        def __init__(self, *args, **kw):
            super().__init__(*args, **kw)
            live[id(self)] = self
            allocated.append(id(self))

        def release(self):
            live.pop(id(self), None)
            super().release()

    monkeypatch.setattr(cl, "Buffer", TrackedBuffer)
    iterations = []

    def interrupt(it, delta, w):
        iterations.append(it)
        if it == 2:
            raise KeyboardInterrupt

    S, D, Q = random_problem(40, 30)
    r = prcl.optimize(S, D, Q, max_iter=2, tol=0)          # a normal run releases everything too
    assert r.iterations == 2 and len(allocated) >= 8 and not live
    with pytest.raises(KeyboardInterrupt):
        prcl.optimize(S, D, Q, progress=interrupt)
    assert iterations == [1, 2]
    assert not live, f"{len(live)} device buffers left behind"


def test_results_stay_finite_on_extreme_but_valid_input(cl_handle):
    rng = np.random.default_rng(5)
    S = 1.0 + 1e-7 * rng.random((33, 35))           # a tiny range: normalisation stretches it
    D = np.round(rng.random((33, 33)))               # only 0 / 1
    D = np.maximum(D, D.T)
    r = prcl.optimize(S, D, None, method="min")
    assert np.all(np.isfinite(r.S))


def test_memory_mapped_input_is_converted_once_into_the_device_buffer(cl_handle, tmp_path):
    """The upload normalises a memmap block by block straight into the device buffer: no
    M x N float32 (or float64) host copy is ever made (numpy allocations, via tracemalloc)."""
    import tracemalloc
    from prcl.icm.dense import opencl_stepper
    from prcl.params import make_params
    from prcl.validate import check_inputs
    if not cl_handle.is_cpu:
        pytest.skip("zero-copy upload is a CPU-device property")
    M, N = 4096, 256
    path = tmp_path / "S.npy"
    np.save(path, np.random.default_rng(0).random((M, N)))          # float64 on disk
    S = np.load(path, mmap_mode="r")
    args = check_inputs(S, None, None)[:3]
    tracemalloc.start()
    try:
        st = opencl_stepper(*args, make_params(method="mul"))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    try:
        got = st.read("shat")
    finally:
        st.close()
    assert peak < 4 * M * N / 2, f"peak host allocation {peak} bytes"
    want = (np.asarray(S) - S.min()) / (S.max() - S.min())
    np.testing.assert_allclose(got, want, atol=1e-7)
