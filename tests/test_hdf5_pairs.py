"""prcl.hdf5 (hloc's global-descriptor files) and prcl.pairs (top-K, pairs file, matches CSV)."""
import csv
import re
import sys
from collections import defaultdict
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.sparse

from prcl import hdf5, pairs
from prcl.errors import InputError
from prcl.hdf5 import NameOrderWarning, list_names, read_descriptors
from prcl.pairs import read_names, top_k, write_matches, write_pairs


def hloc_file(path, descriptors: dict, dataset="global_descriptor", half=False):
    """An HDF5 file as hloc's extract_features writes it: one group per image name (nested
    where the name has '/'), the descriptor in ``global_descriptor``, plus image_size."""
    with h5py.File(path, "w") as f:
        for name, v in descriptors.items():
            grp = f.create_group(name)
            v = np.asarray(v, dtype=np.float32)
            grp.create_dataset(dataset, data=v.astype(np.float16) if half else v)
            grp.create_dataset("image_size", data=np.array([640, 480]))
    return path


@pytest.fixture
def h5(tmp_path):
    rng = np.random.default_rng(0)
    desc = {f"db/{i:04d}.jpg": rng.standard_normal(8) for i in (3, 0, 2, 1)}
    desc.update({f"query/night/{i:03d}.png": rng.standard_normal(8) for i in (1, 0, 2)})
    return hloc_file(tmp_path / "global-feats-netvlad.h5", desc), desc


# ------------------------------------------------------------------------------ HDF5


def test_prefix_sorted_by_name(h5):
    path, desc = h5
    X, names = read_descriptors(path, prefix="db/")
    assert names == [f"db/{i:04d}.jpg" for i in range(4)]
    assert X.dtype == np.float32 and X.shape == (4, 8)
    np.testing.assert_array_equal(X, np.stack([np.float32(desc[n]) for n in names]))
    Xq, qn = read_descriptors(path, prefix="query/")
    assert qn == [f"query/night/{i:03d}.png" for i in range(3)]
    X_all, all_names = read_descriptors(path)
    assert all_names == sorted(desc) and X_all.shape == (7, 8)
    assert list_names(path) == sorted(desc)


def test_names_give_the_order(h5, tmp_path):
    path, desc = h5
    order = ["db/0002.jpg", "db/0000.jpg", "db/0003.jpg"]
    X, names = read_descriptors(path, names=order)
    assert names == order
    np.testing.assert_array_equal(X, np.stack([np.float32(desc[n]) for n in order]))
    lst = tmp_path / "db_list.txt"
    lst.write_text("# database\n" + "\n".join(f"{n} PINHOLE 640 480" for n in order) + "\n\n")
    X2, names2 = read_descriptors(path, names=lst)                 # a list file: hloc's format
    assert names2 == order
    np.testing.assert_array_equal(X2, X)


def test_half_precision_and_row_vectors(tmp_path):
    v = np.array([0.5, -1.25, 3.0], dtype=np.float32)
    p = hloc_file(tmp_path / "half.h5", {"a.jpg": v, "b.jpg": 2 * v}, half=True)
    X, names = read_descriptors(p)
    assert X.dtype == np.float32 and names == ["a.jpg", "b.jpg"]
    np.testing.assert_array_equal(X, [v, 2 * v])                  # exact in float16
    p2 = hloc_file(tmp_path / "row.h5", {"a.jpg": v[None, :]})     # 1 x d is a vector
    assert read_descriptors(p2)[0].shape == (1, 3)


def test_other_dataset_name(tmp_path):
    p = hloc_file(tmp_path / "f.h5", {"a": [1.0, 2.0]}, dataset="desc")
    assert read_descriptors(p, dataset="desc")[0].tolist() == [[1.0, 2.0]]
    with pytest.raises(InputError, match="no group holds a 'global_descriptor' dataset"):
        read_descriptors(p)


def test_errors_name_file_and_group(h5, tmp_path):
    path, _ = h5
    cases = [
        (dict(prefix="database/"), r"no group starting with 'database/' holds a 'global_descriptor' "
                                   r"dataset \(groups with one: 'db/0000.jpg', .* \(7 in all\)\)"),
        (dict(names=["db/0000.jpg", "db/9999.jpg"]), r"no group 'db/9999.jpg'"),
        (dict(names=["db"]), r"group 'db' has no 'global_descriptor' dataset"),
        (dict(names=["db/0000.jpg/image_size"]), r"has no 'global_descriptor'"),
        (dict(names=["db/0000.jpg", "db/0000.jpg"]), r"listed twice"),
        (dict(names=[]), r"list of names is empty"),
        (dict(prefix="db/", names=["db/0000.jpg"]), r"not both"),
    ]
    for kwargs, msg in cases:
        with pytest.raises(InputError, match=msg) as e:
            read_descriptors(path, **kwargs)
        assert str(e.value).startswith(str(path)) and "\n" not in str(e.value)


def test_bad_files(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_descriptors(tmp_path / "missing.h5")
    txt = tmp_path / "not.h5"
    txt.write_text("hello")
    with pytest.raises(InputError, match=r"not.h5: not a readable HDF5 file"):
        read_descriptors(txt)
    p = hloc_file(tmp_path / "ragged.h5", {"a": [1.0, 2.0], "b": [1.0, 2.0, 3.0]})
    with pytest.raises(InputError, match=r"b/global_descriptor has 3 values, 'a' 2"):
        read_descriptors(p)
    p = hloc_file(tmp_path / "nan.h5", {"a": [1.0, 2.0], "b": [np.nan, 2.0]})
    with pytest.raises(InputError, match=r"b/global_descriptor has non-finite values"):
        read_descriptors(p)
    with h5py.File(tmp_path / "mat.h5", "w") as f:
        f.create_group("a").create_dataset("global_descriptor", data=np.ones((2, 3)))
    with pytest.raises(InputError, match=r"a/global_descriptor must be a vector, got shape \(2, 3\)"):
        read_descriptors(tmp_path / "mat.h5")


def test_unpadded_numbers_warn(tmp_path):
    p = hloc_file(tmp_path / "u.h5", {f"img{i}.jpg": [float(i)] for i in (1, 2, 10)})
    with pytest.warns(NameOrderWarning, match="'img10.jpg' before 'img2.jpg'"):
        X, names = read_descriptors(p)
    assert names == ["img1.jpg", "img10.jpg", "img2.jpg"]          # text order, as documented
    X, names = read_descriptors(p, names=["img1.jpg", "img2.jpg", "img10.jpg"])
    assert X[:, 0].tolist() == [1.0, 2.0, 10.0]


def test_missing_h5py_says_how_to_install(h5, monkeypatch):
    monkeypatch.setitem(sys.modules, "h5py", None)                  # import h5py raises ImportError
    with pytest.raises(InputError, match=r"needs h5py: pip install 'prcl\[h5\]'"):
        read_descriptors(h5[0])


def test_pyproject_extras_carry_h5py():
    text = (Path(__file__).parents[1] / "pyproject.toml").read_text()
    extras = {m.group(1): m.group(2) for m in re.finditer(r"^(\w+) = \[(.*?)\]", text, re.M | re.S)}
    assert '"h5py' in extras["h5"]                                     # pip install 'prcl[h5]'
    assert '"h5py' in extras["test"]                                   # CI runs these tests
    assert hdf5.H5_INSTALL == "pip install 'prcl[h5]'"


# ------------------------------------------------------------------------------ top_k


def reference_top_k(S, k):
    """Per column: sort by (-score, row) in pure Python."""
    M, N = S.shape
    return np.array([sorted(range(M), key=lambda i: (-S[i, j], i))[:k] for j in range(N)])


@pytest.mark.parametrize("seed, M, N, k, levels", [
    (0, 40, 30, 5, None), (1, 40, 30, 5, 3), (2, 17, 9, 1, 2), (3, 25, 40, 7, 4), (4, 6, 5, 6, None),
    (5, 6, 5, 20, 2), (6, 50, 3, 49, 5),
])
def test_top_k_matches_reference(seed, M, N, k, levels, monkeypatch):
    monkeypatch.setattr(pairs, "BLOCK_COLS", 7)                     # several column blocks
    rng = np.random.default_rng(seed)
    S = rng.random((M, N)) if levels is None else rng.integers(0, levels, (M, N)).astype(float)
    idx, scores = top_k(S, k, return_scores=True)
    ref = reference_top_k(S, min(k, M))
    np.testing.assert_array_equal(idx, ref)
    np.testing.assert_array_equal(scores, S[ref, np.arange(N)[:, None]])
    assert idx.dtype == np.int64


def test_top_k_ties_go_to_the_lower_index():
    S = np.array([[0.5, 1.0], [0.9, 1.0], [0.9, 1.0], [0.1, 1.0]])
    np.testing.assert_array_equal(top_k(S, 2), [[1, 2], [0, 1]])
    np.testing.assert_array_equal(top_k(np.ones((5, 1)), 3), [[0, 1, 2]])


def test_top_k_memmap_float32(tmp_path):
    rng = np.random.default_rng(9)
    S = rng.random((30, 20)).astype(np.float32)
    np.save(tmp_path / "S.npy", S)
    Smm = np.load(tmp_path / "S.npy", mmap_mode="r")
    np.testing.assert_array_equal(top_k(Smm, 4), reference_top_k(S.astype(np.float64), 4))


@pytest.mark.parametrize("S, k, msg", [
    (np.ones((3, 2)), 0, "k must be a positive integer"),
    (np.ones((3, 2)), 1.5, "k must be a positive integer"),
    (np.ones((3, 2)), True, "k must be a positive integer"),
    (np.array([[1.0, np.nan]]), 1, "S has 1 non-finite value"),
    (np.ones(3), 1, "S must be a 2-D matrix"),
    (scipy.sparse.eye(3, format="csr"), 1, "dense matrix"),
])
def test_top_k_bad(S, k, msg):
    with pytest.raises(InputError, match=msg):
        top_k(S, k)


# ------------------------------------------------------------------------------ pairs / matches


def parse_retrieval(path):
    """hloc.utils.parsers.parse_retrieval, verbatim logic."""
    retrieval = defaultdict(list)
    with open(path, "r") as f:
        for p in f.read().rstrip("\n").split("\n"):
            if len(p) == 0:
                continue
            q, r = p.split()
            retrieval[q].append(r)
    return dict(retrieval)


def test_write_pairs_hloc_format(tmp_path):
    rng = np.random.default_rng(1)
    S = rng.random((12, 5))
    db = [f"db/{i:04d}.jpg" for i in range(12)]
    q = [f"query/{j:03d}.jpg" for j in range(5)]
    p = write_pairs(tmp_path / "pairs.txt", S, 3, db, q)
    lines = p.read_text().splitlines()
    assert len(lines) == 15 and lines[0] == f"{q[0]} {db[int(np.argmax(S[:, 0]))]}"
    got = parse_retrieval(p)
    ref = reference_top_k(S, 3)
    assert got == {q[j]: [db[i] for i in ref[j]] for j in range(5)}


def test_write_pairs_default_names_and_k_above_m(tmp_path):
    S = np.array([[0.1, 0.9], [0.8, 0.2]])
    p = write_pairs(tmp_path / "pairs.txt", S, 10)
    assert p.read_text() == "0 1\n0 0\n1 0\n1 1\n"


def test_write_pairs_errors(tmp_path):
    S = np.ones((3, 2))
    with pytest.raises(InputError, match="database names: 2 names for 3 images"):
        write_pairs(tmp_path / "p.txt", S, 1, ["a", "b"])
    with pytest.raises(InputError, match="query names: 'a b' is empty or holds whitespace"):
        write_pairs(tmp_path / "p.txt", S, 1, None, ["a b", "c"])
    with pytest.raises(InputError, match="unsupported output type '.csv'"):
        write_pairs(tmp_path / "p.csv", S, 1)
    with pytest.raises(InputError, match="does not exist"):
        write_pairs(tmp_path / "no" / "p.txt", S, 1)
    assert not list(tmp_path.iterdir())                           # nothing half-written


def test_write_matches_csv(tmp_path):
    S = np.array([[0.9, 0.1, 0.3], [0.2, 0.8, 0.3], [0.5, 0.7, 0.1]], dtype=np.float32)
    G = np.array([[1, 0, 0], [0, 0, 1], [0, 1, 0]], dtype=bool)
    p = write_matches(tmp_path / "m.csv", S, 2, ["d0", "d,1", "d2"], ["q0", "q1", "q2"], G)
    rows = list(csv.reader(p.open()))
    assert rows[0] == ["query", "rank", "database", "score", "correct"]
    assert rows[1:] == [["q0", "1", "d0", "0.899999976", "1"], ["q0", "2", "d2", "0.5", "0"],
                        ["q1", "1", "d,1", "0.800000012", "0"], ["q1", "2", "d2", "0.699999988", "1"],
                        ["q2", "1", "d0", "0.300000012", "0"], ["q2", "2", "d,1", "0.300000012", "1"]]
    assert float(rows[1][3]) == pytest.approx(0.9) and np.float32(rows[1][3]) == S[0, 0]
    sp = write_matches(tmp_path / "s.csv", S, 2, ["d0", "d,1", "d2"], ["q0", "q1", "q2"],
                       scipy.sparse.csr_matrix(G))
    assert sp.read_text() == p.read_text()
    plain = write_matches(tmp_path / "n.csv", S.astype(np.float64), 1)
    assert plain.read_text().splitlines() == ["query,rank,database,score", "0,1,0,0.89999997615814209",
                                              "1,1,1,0.80000001192092896", "2,1,0,0.30000001192092896"]


def test_write_matches_errors(tmp_path):
    S = np.ones((3, 2))
    with pytest.raises(InputError, match=r"GThard must have the shape of S \(3, 2\)"):
        write_matches(tmp_path / "m.csv", S, 1, GThard=np.ones((2, 3), bool))
    with pytest.raises(InputError, match=r"GThard must have the shape of S"):
        write_matches(tmp_path / "m.csv", S, 1, GThard=scipy.sparse.csr_matrix((2, 3), dtype=bool))
    with pytest.raises(InputError, match="unsupported output type '.txt'"):
        write_matches(tmp_path / "m.txt", S, 1)
    assert not list(tmp_path.iterdir())


def test_read_names(tmp_path):
    p = tmp_path / "list.txt"
    p.write_text("# header\nquery/a.jpg SIMPLE_RADIAL 1 2 3\n\nquery/b.jpg\n")
    assert read_names(p) == ["query/a.jpg", "query/b.jpg"]
    p.write_text("a\nb\na\n")
    with pytest.raises(InputError, match="'a' occurs twice"):
        read_names(p)
    p.write_text("# nothing\n")
    with pytest.raises(InputError, match="holds no image names"):
        read_names(p)
    with pytest.raises(InputError, match="no such file"):
        read_names(tmp_path / "none.txt")
