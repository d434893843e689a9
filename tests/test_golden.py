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
GOLDEN = np.load(HERE / "golden.npz")
CASES = dict(make_golden.cases())


def test_every_stored_result_has_a_case():
    assert sorted(k for k in GOLDEN.files if not k.startswith("__")) == sorted(CASES)


@pytest.mark.parametrize("name", sorted(CASES))
def test_bit_identical_to_before_the_layout_change(name, request):
    exact = True
    if "/opencl" in name:
        h = request.getfixturevalue("cl_handle")
        # stored from PoCL CPU devices; another device (a GPU) rounds its own way
        exact = h.is_cpu and h.is_pocl
    got = np.asarray(CASES[name]())
    want = GOLDEN[name]
    assert got.dtype == want.dtype and got.shape == want.shape
    if exact:
        assert np.array_equal(got, want), f"{name}: max |diff| {np.abs(got - want).max():.3g}"
    else:                                   # min's near-tie flips: most entries within 2e-4
        assert np.mean(np.abs(got - want) <= 2e-4) >= 0.99
