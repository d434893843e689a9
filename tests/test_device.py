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


# --- PRCL_ICD=one: load only the chosen device's OpenCL driver (subprocesses: the ICD loader
# reads its environment once per process) ---------------------------------------------------
ICD_PROBE = r"""
import json, os, sys
import pyopencl as cl
from prcl import device
from prcl.errors import DeviceError
spec = sys.argv[1] or None
h = device.get_handle(spec)
others = []
for d in json.loads(sys.argv[2]):
    try:
        device.get_handle(d)
        others.append([d, "ok"])
    except DeviceError as e:
        others.append([d, str(e)])
print("PROBE " + json.dumps(dict(name=h.device.name, version=h.device.platform.version,
      ids=[d.id for d in device.devices()], platforms=len(cl.get_platforms()), others=others)))
"""


def _probe(spec, others=(), **env):
    import json
    import os
    import subprocess
    import sys
    full = {k: v for k, v in os.environ.items()
            if k not in ("PRCL_DEVICE", "PYOPENCL_CTX", "PRCL_ICD", "OCL_ICD_FILENAMES", "OCL_ICD_VENDORS")}
    full.update(env)
    p = subprocess.run([sys.executable, "-c", ICD_PROBE, spec or "", json.dumps(list(others))],
                       capture_output=True, text=True, env=full, timeout=300)
    line = next((ln for ln in p.stdout.splitlines() if ln.startswith("PROBE ")), None)
    assert p.returncode == 0 and line, p.stderr[-2000:]
    return json.loads(line[len("PROBE "):])


def test_icd_inventory_is_the_platform_list(cl_handle):
    inv = device.icd_inventory()
    assert inv is not None
    assert [(e[0], e[2].name) for e in inv] == [(d.id, d.name) for d in prcl.devices()]
    assert all(e[3] is None or e[3].startswith("/") for e in inv)


def test_one_icd_per_device_keeps_the_ids(cl_handle):
    devs = prcl.devices()
    libs = {e[0]: e[3] for e in device.icd_inventory()}
    for d in devs:
        others = [o.id for o in devs if libs[o.id] != libs[d.id]]
        r = _probe(d.id, others, PRCL_ICD="one")
        assert r["name"] == d.name and d.id in r["ids"]
        if libs[d.id] is not None:       # only the platforms of that driver are loaded
            assert r["platforms"] == len({o.id.split(":")[0] for o in devs if libs[o.id] == libs[d.id]})
            for oid, msg in r["others"]:
                assert "PRCL_ICD=one" in msg and "unknown OpenCL device id" in msg, msg
    # the environment picks the device as before: PYOPENCL_CTX, PRCL_DEVICE over it
    last = devs[-1]
    assert _probe(None, PRCL_ICD="one", PYOPENCL_CTX=last.id)["name"] == last.name
    assert _probe(None, PRCL_ICD="one", PYOPENCL_CTX=last.id,
                  PRCL_DEVICE=devs[0].id)["name"] == devs[0].name
    default = next(d for d in devs if d.default)
    assert _probe(None, PRCL_ICD="one")["name"] == default.name


def test_one_icd_leaves_a_user_choice_of_the_loader_alone(cl_handle):
    """OCL_ICD_VENDORS set by the user: nothing restricted, every platform listed."""
    import os
    vendors = os.environ.get("OPENCL_VENDOR_PATH") or "/etc/OpenCL/vendors"
    r = _probe(None, PRCL_ICD="one", OCL_ICD_VENDORS=vendors)
    assert r == _probe(None, OCL_ICD_VENDORS=vendors)  # as if PRCL_ICD were not set
    r_all = _probe(None)                              # without PRCL_ICD: every driver
    assert r_all["ids"] == [d.id for d in prcl.devices()]


def test_one_icd_is_too_late_after_a_listing(cl_handle):
    """Once this process listed the platforms, load_one_icd changes nothing."""
    prcl.devices()
    assert device.load_one_icd(None) is False
