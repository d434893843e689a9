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
    ref = prcl.optimize(S, D, None, max_iter=3, tol=0, backend="numpy", preset="paper")
    for d in prcl.devices():
        r = prcl.optimize(S, D, None, max_iter=3, tol=0, device=d.id, preset="paper")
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
    t = {"GPU": cl.device_type.GPU, "CPU": cl.device_type.CPU, "ALL": cl.device_type.ALL}[kind]
    return (idx, SimpleNamespace(version=version), SimpleNamespace(type=t, max_compute_units=units))


def test_ranking_prefers_gpu_then_newest_pocl():
    a = fake_entry("0:0", "CPU", "OpenCL 3.0 PoCL 3.0-rc2  Linux")
    b = fake_entry("1:0", "CPU", "OpenCL 3.0 PoCL 3.1+debian  Linux")
    c = fake_entry("2:0", "GPU", "OpenCL 3.0 CUDA 12.4")
    assert max([a, b], key=device._rank) is b
    assert max([a, b, c], key=device._rank) is c
    d = fake_entry("3:0", "CPU", "OpenCL 3.0 PoCL 3.0  Linux")
    assert max([a, d], key=device._rank) is d             # a release beats its rc
    e = fake_entry("4:0", "ALL", "OpenCL 1.2 (Oclgrind 21.10)")   # a simulator: every type
    assert max([e, a], key=device._rank) is a and device._type_name(e[2]) == "OTHER"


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
    from prcl.seqlines import seq_defines
    k = cl_handle.kernel(["seqconv.cl"], "prcl_seqconv", seq_defines(11, mean=True, causal=False))
    limit = k.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE, cl_handle.device)
    for want in (1, 3, 64, 10 ** 6):
        size = cl_handle.local_size(k, want)
        assert size & (size - 1) == 0 and 1 <= size <= min(max(want, 1), limit)


# --- one_driver_env: the environment that restricts a NEW process to one OpenCL driver. The
# ICD loader reads its environment once per process, so every check runs in a subprocess.
CHILD = r"""
import json, sys
import pyopencl as cl
from prcl import device
from prcl.errors import DeviceError
out = {}
try:
    h = device.get_handle(None)
    out["device"] = [h.device.name, h.device.platform.version,
                     next(e[0] for e in device._all_devices() if e[2] == h.device)]
except DeviceError as e:
    out["error"] = str(e)
try:
    out["platforms"] = [p.version for p in cl.get_platforms()]
except cl.Error:
    out["platforms"] = []
out["others"] = {}
for spec in json.loads(sys.argv[1]):
    try:
        device.get_handle(spec)
        out["others"][spec] = "ok"
    except DeviceError as e:
        out["others"][spec] = str(e)
print("CHILD " + json.dumps(out))
"""

ENV_CODE = r"""
import json, sys
from prcl import device
from prcl.errors import DeviceError
out = {}
for spec in json.loads(sys.argv[1]):
    try:
        out[spec] = device.one_driver_env(spec)
    except DeviceError as e:
        out[spec] = str(e)
print("CHILD " + json.dumps(out))
"""

_CLEAN = ("PRCL_DEVICE", "PYOPENCL_CTX", "OCL_ICD_FILENAMES", "OCL_ICD_VENDORS", "POCL_DEVICES")


def _run(code, arg, **env):
    import json
    import os
    import subprocess
    import sys
    full = {k: v for k, v in os.environ.items() if k not in _CLEAN}
    full.update(env)
    p = subprocess.run([sys.executable, "-c", code, json.dumps(arg)], capture_output=True,
                       text=True, env=full, timeout=300)
    line = next((ln for ln in p.stdout.splitlines() if ln.startswith("CHILD ")), None)
    assert p.returncode == 0 and line, p.stderr[-2000:]
    return json.loads(line[len("CHILD "):])


def _platform_versions():
    return [p.version for p in device._platforms()]


def _unrestricted():
    """Skip where this test process's own ICD loader is restricted (OCL_ICD_VENDORS /
    OCL_ICD_FILENAMES set, e.g. to test with one driver): its device list is then not the
    list of every installed driver that the clean child processes see."""
    import os
    set_ = [k for k in ("OCL_ICD_VENDORS", "OCL_ICD_FILENAMES") if os.environ.get(k)]
    if set_:
        pytest.skip(f"this process's OpenCL loader is restricted by {', '.join(set_)}")


def test_one_driver_env_restricts_a_new_process(cl_handle, monkeypatch):
    import os
    for k in _CLEAN:
        monkeypatch.delenv(k, raising=False)
    devs = prcl.devices()
    full = _platform_versions()
    seen = {}
    for d in devs:
        env = device.one_driver_env(d.id)
        assert set(env) == {"OCL_ICD_FILENAMES", "OCL_ICD_VENDORS", "PRCL_DEVICE"}
        assert env["OCL_ICD_VENDORS"] == device.NO_VENDORS and not os.path.exists(device.NO_VENDORS)
        assert env["OCL_ICD_FILENAMES"] in device.driver_libraries()
        r = _run(CHILD, ["9:0"], **env)
        version = full[int(d.id.split(":")[0])]
        # the new process chose this very device (PRCL_DEVICE is its id there) ...
        assert r["device"][:2] == [d.name, version] and r["device"][2] == env["PRCL_DEVICE"]
        assert env["PRCL_DEVICE"].split(":")[1] == d.id.split(":")[1]
        # ... and sees only platforms of the full list, its device's among them
        assert version in r["platforms"] and set(r["platforms"]) <= set(full)
        assert "restricted by OCL_ICD_FILENAMES=" in r["others"]["9:0"]
        seen.setdefault(env["OCL_ICD_FILENAMES"], r["platforms"])
    # distinct drivers: disjoint platform lists that together are the full list (of the
    # platforms with devices: Mesa's Clover and Rusticl without RUSTICL_ENABLE offer none)
    with_devices = [full[int(d.id.split(":")[0])] for d in devs if d.id.endswith(":0")]
    merged = [v for plats in seen.values() for v in plats if v in with_devices]
    assert sorted(merged) == sorted(with_devices)
    if len(seen) > 1:
        assert all(len(plats) < len(full) for plats in seen.values())
    # no device argument: the default (PRCL_DEVICE / PYOPENCL_CTX / the best), as get_handle
    default = next(d for d in devs if d.default)
    assert device.one_driver_env(None) == device.one_driver_env(default.id)
    monkeypatch.setenv("PYOPENCL_CTX", devs[-1].id)
    assert device.one_driver_env(None) == device.one_driver_env(devs[-1].id)
    with pytest.raises(DeviceError, match="unknown OpenCL device id '99:0'"):
        device.one_driver_env("99:0")


def test_without_the_environment_every_driver_is_loaded(cl_handle):
    _unrestricted()
    r = _run(CHILD, [d.id for d in prcl.devices()])
    assert r["platforms"] == _platform_versions()
    assert all(v == "ok" for v in r["others"].values())


def test_one_driver_env_follows_the_driver_environment(cl_handle):
    """POCL_DEVICES="pthread pthread": two devices per PoCL platform; the probes inherit the
    environment, so the second device of platform 0 is found (nothing is cached)."""
    env = {"POCL_DEVICES": "pthread pthread"}
    got = _run(ENV_CODE, ["0:1"], **env)["0:1"]
    assert isinstance(got, dict), got
    assert got["PRCL_DEVICE"].endswith(":1")
    r = _run(CHILD, [], **env, **got)
    first = _run(CHILD, [])["platforms"][0]               # platform 0 of a clean process
    assert r["device"][1] == first and r["device"][2] == got["PRCL_DEVICE"]
    # the same id without that driver environment does not exist: an error, not a stale answer
    assert "unknown OpenCL device id '0:1'" in _run(ENV_CODE, ["0:1"])["0:1"]


def test_platforms_without_devices_are_an_error_not_a_crash(cl_handle, monkeypatch):
    monkeypatch.setenv("POCL_DEVICES", "none")             # PoCL: platforms with no device
    probes = device.probe_drivers()
    assert probes and all(isinstance(r, list) for r in probes.values()), probes
    assert any(r for r in probes.values()) and all(not p[3] for r in probes.values() for p in r)
    msg = _run(ENV_CODE, [""], POCL_DEVICES="none")[""]
    assert isinstance(msg, str) and "offer no device" in msg


def test_a_library_that_is_not_an_icd_offers_nothing(cl_handle, tmp_path):
    probes = device.probe_drivers(["libm.so.6", str(tmp_path / "libnothing.so")])
    assert probes == {"libm.so.6": [], str(tmp_path / "libnothing.so"): []}


def test_a_wrong_or_missing_library_is_an_error(cl_handle, monkeypatch):
    """The reviewer's case: the library list does not hold the device's driver (e.g. a wrong
    mapping). The probe shows it, and one_driver_env refuses instead of another device."""
    for k in _CLEAN:
        monkeypatch.delenv(k, raising=False)
    libs = device.driver_libraries()
    for d in prcl.devices():
        mine = device.one_driver_env(d.id)["OCL_ICD_FILENAMES"]
        others = [lib for lib in libs if lib != mine] + ["libm.so.6"]
        monkeypatch.setattr(device, "driver_libraries", lambda others=others: others)
        with pytest.raises(DeviceError, match=rf"no OpenCL driver library offers device {d.id} .*"
                                              r"libm\.so\.6: no OpenCL platform"):
            device.one_driver_env(d.id)
        monkeypatch.undo()


def test_two_libraries_offering_the_device_are_an_error(cl_handle, monkeypatch):
    """Two candidates list the same platform (one file as a bare soname and as a path):
    which one holds the device is not decided silently; the error names both. The same path
    named twice is one candidate. Self-contained: where the device's driver is registered by
    its full path (the PyPI wheel alone), the bare soname is made loadable for the probes
    through LD_LIBRARY_PATH, so the situation exists on every machine."""
    import os
    for k in _CLEAN:
        monkeypatch.delenv(k, raising=False)
    d = next(x for x in prcl.devices() if x.default)
    lib = device.one_driver_env(d.id)["OCL_ICD_FILENAMES"]
    if "/" in lib:                   # registered by path: its soname is found beside it
        path, lib = lib, os.path.basename(lib)
        old = os.environ.get("LD_LIBRARY_PATH", "")
        monkeypatch.setenv("LD_LIBRARY_PATH", os.path.dirname(path) + (":" + old if old else ""))
    else:                            # registered by soname: the file this process mapped
        with open("/proc/self/maps") as f:
            mapped = [ln.split()[-1] for ln in f if ln.split()[-1].startswith("/")]
        path = next(m for m in mapped if os.path.basename(m) == lib)
    monkeypatch.setattr(device, "driver_libraries", lambda: [lib, path])
    with pytest.raises(DeviceError, match=f"more than one OpenCL driver library offers device "
                                          f"{d.id} .*{lib}, {path}"):
        device.one_driver_env(d.id)
    monkeypatch.undo()
    monkeypatch.setenv("OCL_ICD_FILENAMES", f"{path}:{os.path.dirname(path)}/./{lib}:{lib}")
    assert [x for x in device.driver_libraries() if x.endswith(lib)][:2] == [path, lib]


def test_pick_driver_rules():
    a = ["P", "V", "OpenCL 3.0 A", [["cpu", 2, 4]]]
    b = ["P", "V", "OpenCL 3.0 B", [["cpu", 2, 4]]]
    assert device.pick_driver(a, 0, {"x": [b], "y": [b, a]}) == ("y", 1)
    assert device.pick_driver(a, 1, {"x": [a, b, a]}) == ("x", 2)      # the 2nd of two alike
    with pytest.raises(DeviceError, match=r"no OpenCL driver library .*x: the probe failed"):
        device.pick_driver(a, 0, {"x": "the probe failed (exit 1)", "y": [b]})
    with pytest.raises(DeviceError, match="more than one"):
        device.pick_driver(a, 0, {"x": [a], "y": [a]})
    with pytest.raises(DeviceError, match="full list has more"):
        device.pick_driver(a, 1, {"x": [a]})
    changed = ["P", "V", "OpenCL 3.0 A", [["cpu", 2, 2]]]        # another device set: no match
    with pytest.raises(DeviceError, match="no OpenCL driver library"):
        device.pick_driver(a, 0, {"x": [changed]})


def test_cli_devices_env(cl_handle, monkeypatch):
    import json
    import shlex
    import shutil
    import subprocess
    import sys
    from click.testing import CliRunner
    from cli.main import cli
    _unrestricted()
    for k in _CLEAN:
        monkeypatch.delenv(k, raising=False)
    d = prcl.devices()[-1]
    runner = CliRunner()
    r = runner.invoke(cli, ["devices", "--env", d.id])
    assert r.exit_code == 0, r.output
    lines = [ln for ln in r.output.splitlines() if not ln.startswith("#")]
    assigned = dict(shlex.split(ln)[1].split("=", 1) for ln in lines)
    assert all(ln.startswith("export ") for ln in lines)
    want = device.one_driver_env(d.id)
    assert assigned == want
    r = runner.invoke(cli, ["devices", "--env", d.id, "--json"])
    assert r.exit_code == 0 and json.loads(r.output) == want
    r = runner.invoke(cli, ["devices", "--env", "99:0"])
    assert r.exit_code == 1 and "unknown OpenCL device id '99:0'" in r.output
    assert "Traceback" not in r.output
    bash = shutil.which("bash")
    if bash is None:
        return
    # the documented use: eval it in a shell, then run prcl there
    script = (f'eval "$({shlex.quote(sys.executable)} -m cli.main devices --env {d.id})" && '
              f'{shlex.quote(sys.executable)} -m cli.main devices')
    p = subprocess.run([bash, "-c", script], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    listed = [ln for ln in p.stdout.splitlines() if ln.startswith("platform")]
    assert d.name in p.stdout and 1 <= len(listed) <= len(_platform_versions())
    if len(device.probe_drivers()) > 1:
        assert len(listed) < len(_platform_versions())
    assert "only some OpenCL drivers are offered" in p.stderr
