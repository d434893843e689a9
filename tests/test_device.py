"""Device selection, ids, the missing-driver message, work-group sizes."""
from types import SimpleNamespace

import numpy as np
import pytest

import prcl
from prcl import device
from prcl.errors import DeviceError


def test_devices_lists_ids_and_one_default(cl_handle):
    devs = prcl.devices()
    assert devs and sum(d.default for d in devs) == 1
    for d in devs:
        p, _, i = d.id.partition(":")
        assert p.isdigit() and i.isdigit()
        assert d.global_mem > 0 and d.max_alloc > 0 and d.type in ("CPU", "GPU", "ACC", "OTHER")
        assert d.id in str(d)


def test_every_listed_device_runs_and_agrees(cl_handle):
    rng = np.random.default_rng(1)
    S = rng.random((19, 23))
    D = rng.random((19, 19)); D = (D + D.T) / 2
    ref = prcl.optimize(S, D, None, max_iter=3, tol=0, backend="numpy")
    for d in prcl.devices():
        r = prcl.optimize(S, D, None, max_iter=3, tol=0, device=d.id)
        assert np.abs(r.S - ref.S).max() < 2e-4, d


def test_env_selects_the_device(cl_handle, monkeypatch):
    devs = prcl.devices()
    last = devs[-1]
    monkeypatch.delenv("PRCL_DEVICE", raising=False)
    monkeypatch.setenv("PYOPENCL_CTX", last.id)
    assert device.get_handle(None).device.name == last.name
    monkeypatch.setenv("PRCL_DEVICE", devs[0].id)        # PRCL_DEVICE wins over PYOPENCL_CTX
    assert device.get_handle(None).device.name == devs[0].name


def test_substring_selection(cl_handle):
    h = device.get_handle("portable")
    assert "portable" in h.device.platform.name.lower()
    with pytest.raises(DeviceError, match="no OpenCL device matches"):
        device.get_handle("portable:no-such-device-name")


def fake_entry(idx, kind, version, units=2):
    cl = device._cl()
    t = {"GPU": cl.device_type.GPU, "CPU": cl.device_type.CPU}[kind]
    return (idx, SimpleNamespace(version=version), SimpleNamespace(type=t, max_compute_units=units))


def test_ranking_prefers_gpu_then_newest_pocl():
    a = fake_entry("0:0", "CPU", "OpenCL 3.0 PoCL 3.0-rc2  Linux")
    b = fake_entry("1:0", "CPU", "OpenCL 3.0 PoCL 3.1+debian  Linux")
    c = fake_entry("2:0", "GPU", "OpenCL 3.0 CUDA 12.4")
    assert max([a, b], key=device._rank) is b
    assert max([a, b, c], key=device._rank) is c
    d = fake_entry("3:0", "CPU", "OpenCL 3.0 PoCL 3.0  Linux")
    assert max([a, d], key=device._rank) is d             # a release beats its rc


def test_missing_driver_names_the_fix(monkeypatch):
    cl = device._cl()
    monkeypatch.setattr(cl, "get_platforms", lambda: [])
    with pytest.raises(DeviceError, match=r"no OpenCL platform found.*pip install 'pyopencl\[pocl\]'.*pocl-opencl-icd"):
        device.get_handle("0:0")

    def boom():
        raise cl.LogicError("clGetPlatformIDs failed: PLATFORM_NOT_FOUND_KHR")
    monkeypatch.setattr(cl, "get_platforms", boom)
    with pytest.raises(DeviceError, match=r"no OpenCL platform found \(.*PLATFORM_NOT_FOUND"):
        prcl.devices()


def test_local_size_respects_the_built_kernel(cl_handle):
    cl = cl_handle.cl
    from prcl.seqconv import seq_defines
    k = cl_handle.kernel(["seqconv.cl"], "prcl_seqconv", seq_defines(11, mean=True, causal=False))
    limit = k.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE, cl_handle.device)
    for want in (1, 3, 64, 10 ** 6):
        size = cl_handle.local_size(k, want)
        assert size & (size - 1) == 0 and 1 <= size <= min(max(want, 1), limit)
