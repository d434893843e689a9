"""Issue 27: embedded limits, emulated (prcl.limits, PRCL_LIMITS). Every selftest path runs on
the PoCL device with its facts lowered to a small embedded GPU's (work-group 64 / 256, local
memory 16 / 32 KiB, largest buffer 128 MiB), on the discrete-device path (unified=0: explicit
copies, no ALLOC_HOST_PTR / USE_HOST_PTR buffers, no host-BLAS default) and planned as a GPU
(cpu=0); the launches are recorded and must respect the lowered work-group size. A problem
that no longer fits is a DeviceMemoryError naming the limit."""
import numpy as np
import pyopencl
import pytest

import prcl
from prcl import device, selftest
from prcl.errors import DeviceMemoryError, InputError
from prcl.icm.reduce import default_path
from prcl.limits import LIMITS_ENV, device_limits, parse_limits
from prcl.memory import empty_matrix

SPECS = ["wg=64,local=16K,alloc=128M", "wg=256,local=32K,alloc=128M,unified=0",
         "cpu=0,wg=64,local=16K,alloc=128M"]


def test_parse_limits(cl_handle):
    assert parse_limits("wg=64, local=16K,alloc=128M") == {"wg": 64, "local": 16 << 10,
                                                            "alloc": 128 << 20}
    assert parse_limits({"global": "1G", "unified": 0}) == {"global": 1 << 30, "unified": 0}
    assert parse_limits(None) == {} and parse_limits("") == {}
    for bad, what in (("wg", "key=value"), ("warp=32", "unknown key"), ("wg=abc", "count or size"),
                      ("unified=2", "0 or 1"), ("wg=0", ">= 1"), ("cpu=0,unified=1", "cpu=0")):
        with pytest.raises(InputError, match=what) as info:
            device_limits(cl_handle.device, True, bad)
        assert "\n" not in str(info.value)


def test_limits_make_their_own_handle(cl_handle, monkeypatch):
    dev = cl_handle.device
    monkeypatch.setenv(LIMITS_ENV, "wg=64,local=16K")
    h = device.get_handle(None)
    assert h is not cl_handle and h.device == dev
    assert (h.limits.max_work_group, h.limits.local_mem) == (64, 16 << 10)
    assert h.limits.emulated == ("wg", "local") and "emulated: wg, local" in h.limits.describe()
    # a value at or above the device's changes nothing
    monkeypatch.setenv(LIMITS_ENV, f"wg={dev.max_work_group_size * 2}")
    assert device.get_handle(None).limits.max_work_group == dev.max_work_group_size
    monkeypatch.delenv(LIMITS_ENV)
    assert device.get_handle(None) is cl_handle


def test_discrete_path_on_a_cpu_device(cl_handle, monkeypatch):
    monkeypatch.setenv(LIMITS_ENV, "unified=0")
    h = device.get_handle(None)
    assert not h.unified and h.is_cpu == cl_handle.is_cpu
    assert default_path(h, "mul") == "opencl" and default_path(cl_handle, "mul") == "blas"
    buf = empty_matrix(h, 5, 7)
    assert not buf.flags & pyopencl.mem_flags.ALLOC_HOST_PTR
    monkeypatch.setenv(LIMITS_ENV, "cpu=0")
    g = device.get_handle(None)
    assert not g.is_cpu and not g.unified and "planned as a GPU" in g.limits.describe()


@pytest.mark.parametrize("spec", SPECS)
def test_every_path_under_embedded_limits(cl_handle, monkeypatch, spec):
    monkeypatch.setenv(LIMITS_ENV, spec)
    want = parse_limits(spec)
    groups, host_buffers = [], []
    grid = device.Kernel.grid

    def recording_grid(self, items, local=None):
        g, l = grid(self, items, local)
        if l is not None:
            groups.append((self.name, int(np.prod(l))))
        return g, l
    monkeypatch.setattr(device.Kernel, "grid", recording_grid)
    real_buffer = pyopencl.Buffer

    def recording_buffer(context, flags, *args, **kw):
        if flags & (pyopencl.mem_flags.ALLOC_HOST_PTR | pyopencl.mem_flags.USE_HOST_PTR):
            host_buffers.append(flags)
        return real_buffer(context, flags, *args, **kw)
    monkeypatch.setattr(pyopencl, "Buffer", recording_buffer)
    report = selftest.run(None, size="tiny")
    assert report.limits["wg"] == want["wg"] and report.limits["local"] == want["local"]
    assert report.ok, [r for r in report.rows if not r.ok]
    assert groups and max(n for _, n in groups) <= want["wg"], max(groups, key=lambda x: x[1])
    if want.get("unified") == 0 or want.get("cpu") == 0:
        assert not host_buffers, f"{len(host_buffers)} host-memory buffers on the discrete path"
    else:
        assert host_buffers           # the unified path does use them (the check can fail)


def test_too_big_for_the_emulated_buffer_size(cl_handle, monkeypatch):
    monkeypatch.setenv(LIMITS_ENV, "alloc=128M")
    h = device.get_handle(None)
    with pytest.raises(DeviceMemoryError, match=r"exceeds the largest buffer .*128.0 MiB, emulated"):
        empty_matrix(h, 6000, 5600)
    rng = np.random.default_rng(0)
    X_db, X_q = rng.standard_normal((6000, 8)), rng.standard_normal((5600, 8))
    with pytest.raises(DeviceMemoryError, match=r"6000 x 5600 run needs single buffers .* at most 0.12 GiB"):
        prcl.optimize_descriptors(X_db, X_q, max_iter=1, preset="paper")
    assert cl_handle.limits.max_alloc > 128 << 20


def test_selftest_row_names_the_memory_error(cl_handle, monkeypatch):
    monkeypatch.setenv(LIMITS_ENV, "alloc=4K")
    report = selftest.run(None, size="small", only=["dense.mul.opencl"])
    dense, = report.rows
    assert not dense.ok and dense.note.startswith("DeviceMemoryError: a 41 x 33 run needs single buffers")
    assert not report.ok and "alloc" in report.limits["emulated"]
