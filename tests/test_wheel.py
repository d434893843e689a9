"""The wheel carries the kernels and the demo data: a non-editable install in a fresh venv works.

The fresh venv must not depend on what the *base* interpreter happens to have: a venv made
with system_site_packages=True from inside a venv sees the base's site-packages, not the
running environment's (on a new machine the base has no numpy and no pyopencl). So the venv
is isolated and a .pth file names the running environment's own site-packages folders: the
dependencies come from exactly what this test run uses, while prcl itself comes only from the
wheel (the editable install's .pth finder in those folders is not processed: a path listed
in a .pth file is added to sys.path, its own .pth files are not read).
"""
import os
import site
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import sys, numpy as np, prcl
from pathlib import Path
here = Path(prcl.__file__).resolve().parent
assert sys.prefix in str(here), (sys.prefix, here)          # the installed copy, not the checkout
import numpy, pyopencl, click
named = [l.strip() for l in open(Path(sys.argv[1])) if l.strip()]
for mod in (numpy, pyopencl, click):                         # deps: exactly the .pth's folders
    assert any(mod.__file__.startswith(p + "/") for p in named), (mod.__file__, named)
from prcl.device import kernel_dir
assert kernel_dir() == here / "kernels", kernel_dir()
rng = np.random.default_rng(0)
S = rng.random((23, 29)); D = rng.random((23, 23)); D = (D + D.T) / 2; Q = rng.random((29, 29)); Q = (Q + Q.T) / 2
a = prcl.optimize(S, D, Q, method="min", max_iter=3, tol=0)
b = prcl.optimize(S, D, Q, method="min", max_iter=3, tol=0, backend="numpy")
assert np.mean(np.abs(a.S - b.S) > 2e-4) < 2e-3
assert (here / "data" / "gardenspoint_day_right__night_right.npz").is_file()
print("OK", a.device)
"""


def running_site_packages():
    """The site-packages folders of the running interpreter (numpy, pyopencl, click live there)."""
    paths = [sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]]
    paths += site.getsitepackages() if hasattr(site, "getsitepackages") else []
    return [p for p in dict.fromkeys(paths) if Path(p).is_dir()]


@pytest.mark.skipif(not (ROOT / "pyproject.toml").is_file(), reason="not a source checkout")
def test_wheel_installs_and_runs(tmp_path, cl_handle):
    dist = tmp_path / "dist"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(ROOT)],
                           capture_output=True, text=True, cwd=tmp_path)
    assert build.returncode == 0, build.stderr[-3000:]
    wheels = list(dist.glob("prcl-*.whl"))
    assert len(wheels) == 1
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(system_site_packages=False, with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    (Path(purelib) / "_prcl_test_deps.pth").write_text("\n".join(running_site_packages()) + "\n")
    inst = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheels[0])],
                          capture_output=True, text=True, cwd=tmp_path)
    assert inst.returncode == 0, inst.stderr[-3000:]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    run = subprocess.run([str(py), "-c", SCRIPT, str(Path(purelib) / "_prcl_test_deps.pth")],
                         capture_output=True, text=True, cwd=tmp_path, env=env)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    assert run.stdout.startswith("OK")
    cli = subprocess.run([str(env_dir / "bin" / "prcl"), "--help"], capture_output=True, text=True,
                         cwd=tmp_path, env=env)
    assert cli.returncode == 0, cli.stderr[-2000:]
