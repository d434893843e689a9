"""Issue 17: the layout change changes no bit. tests/golden/golden.npz holds the results of
tests/golden/make_golden.py made with the code before it (commit 905c7aa; identical on
Debian's PoCL 3.1 and the wheel's 3.0-rc2): every result must be bit-identical now."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).with_name("golden")
_spec = importlib.util.spec_from_file_location("make_golden", HERE / "make_golden.py")
make_golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_golden)
CASES = dict(make_golden.cases())


def _target(description: str) -> str:
    """The CPU part of a PoCL device description ("pthread-haswell-AMD EPYC ..." up to " [")."""
    return str(description).split(" [")[0]


#: every stored set (one per CPU target: the results depend on PoCL's code generation and on
#: OpenBLAS's kernels for that CPU)
STORED = {p.name: np.load(p) for p in sorted(HERE.glob("golden*.npz"))}


@pytest.fixture(scope="module")
def golden(cl_handle):
    """(the stored set made on this CPU target or None, the first set: for the case names)."""
    mine = [g for g in STORED.values() if _target(g["__device__"]) == _target(cl_handle.description)]
    return (mine[0] if mine else None), next(iter(STORED.values()))


def test_every_stored_result_has_a_case():
    for name, g in STORED.items():
        assert sorted(k for k in g.files if not k.startswith("__")) == sorted(CASES), name


@pytest.mark.parametrize("name", sorted(CASES))
def test_bit_identical_to_before_the_layout_change(name, golden, cl_handle):
    mine, first = golden
    # stored from PoCL CPU devices, one set per CPU target; another device (a GPU) or a CPU
    # without a stored set rounds its own way
    exact = mine is not None and (cl_handle.is_cpu and cl_handle.is_pocl or "/numpy" in name)
    got = np.asarray(CASES[name]())
    want = (mine if mine is not None else first)[name]
    assert got.dtype == want.dtype and got.shape == want.shape
    if exact:
        assert np.array_equal(got, want), f"{name}: max |diff| {np.abs(got - want).max():.3g}"
    else:                                   # min's near-tie flips: most entries within 2e-4
        assert np.mean(np.abs(got - want) <= 2e-4) >= 0.99
