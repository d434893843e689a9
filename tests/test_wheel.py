"""The wheel carries the kernels and the demo data: a non-editable install in a fresh venv works."""
import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import sys, numpy as np, prcl
from pathlib import Path
here = Path(prcl.__file__).resolve().parent
assert sys.prefix in str(here), (sys.prefix, here)          # the installed copy, not the checkout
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


@pytest.mark.skipif(not (ROOT / "pyproject.toml").is_file(), reason="not a source checkout")
def test_wheel_installs_and_runs(tmp_path, cl_handle):
    dist = tmp_path / "dist"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(ROOT)],
                           capture_output=True, text=True, cwd=tmp_path)
    assert build.returncode == 0, build.stderr[-3000:]
    wheels = list(dist.glob("prcl-*.whl"))
    assert len(wheels) == 1
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(system_site_packages=True, with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    inst = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheels[0])],
                          capture_output=True, text=True, cwd=tmp_path)
    assert inst.returncode == 0, inst.stderr[-3000:]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    run = subprocess.run([str(py), "-c", SCRIPT], capture_output=True, text=True, cwd=tmp_path, env=env)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    assert run.stdout.startswith("OK")
    cli = subprocess.run([str(env_dir / "bin" / "prcl"), "--help"], capture_output=True, text=True,
                         cwd=tmp_path, env=env)
    assert cli.returncode == 0, cli.stderr[-2000:]
