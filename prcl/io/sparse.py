"""Sparse matrices and ground truth from files: an ``.npz`` in scipy.sparse.save_npz's layout
(a candidate run's result, ``prcl gt``'s sparse ground truth) read as stored and checked part
by part; similarity files (:func:`load_similarity`) and ground-truth files
(:func:`load_ground_truth`: GThard / GTsoft, dense or sparse) with their shapes checked."""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..validate import as_ground_truth
from .read import NpzArrays, _pick, check_readable, label, load_array, open_bundle

SPARSE_KEYS = ("data", "indices", "indptr", "format", "shape")


def is_sparse_layout(arrays) -> bool:
    """Whether a mapping of an .npz's arrays holds scipy.sparse.save_npz's layout."""
    return all(k in arrays for k in SPARSE_KEYS)


def _int_vector(A, what):
    A = np.asarray(A)
    if A.ndim != 1 or A.dtype.kind not in "iu":
        raise InputError(f"{what} must be a 1-D integer array, got dtype {A.dtype} with shape {A.shape}")
    return A


def _sparse_parts(path, fmt, shape, data, indices, indptr, prefix=""):
    """A scipy.sparse csr / csc matrix from its arrays, each checked (InputError naming path):
    the format, a 2-D shape, indptr of the major axis' length + 1 rising from 0 to nnz, the
    indices inside the minor axis, data 1-D of nnz values."""
    import scipy.sparse
    try:
        fmt = np.asarray(fmt).item() if np.ndim(fmt) == 0 else fmt
        fmt = fmt.decode("ascii", "replace") if isinstance(fmt, bytes) else str(fmt)
        if fmt not in ("csr", "csc"):
            raise InputError(f"sparse matrices are read in the formats csr and csc, got {fmt!r}")
        shape = _int_vector(shape, f"{prefix}shape")
        if shape.shape != (2,) or shape.min() < 1:
            raise InputError(f"{prefix}shape must be two positive sizes M, N, got {shape.tolist()}")
        M, N = int(shape[0]), int(shape[1])
        major, minor = (M, N) if fmt == "csr" else (N, M)
        indptr = _int_vector(indptr, f"{prefix}indptr")
        indices = _int_vector(indices, f"{prefix}indices")
        data = np.asarray(data)
        if data.ndim != 1:
            raise InputError(f"{prefix}data must be 1-D, got shape {data.shape}")
        if indptr.shape != (major + 1,):
            raise InputError(f"{prefix}indptr must hold {major + 1} offsets for a {M} x {N} "
                             f"{fmt} matrix, got {indptr.size}")
        nnz = indices.size
        if indptr[0] != 0 or indptr[-1] != nnz or np.any(np.diff(indptr) < 0):
            raise InputError(f"{prefix}indptr must rise from 0 to the {nnz} stored entries")
        if data.size != nnz:
            raise InputError(f"{prefix}data holds {data.size} values for {nnz} indices")
        if nnz and (indices.min() < 0 or indices.max() >= minor):
            raise InputError(f"{prefix}indices must lie in 0..{minor - 1}")
    except InputError as e:
        raise InputError(f"{path}: not a readable sparse matrix ({e})") from None
    cls = scipy.sparse.csr_matrix if fmt == "csr" else scipy.sparse.csc_matrix
    return cls((data, indices, indptr), shape=(M, N))


def _sparse_from(path, arrays):
    return _sparse_parts(path, arrays["format"], arrays["shape"], arrays["data"],
                         arrays["indices"], arrays["indptr"])


def load_similarity(path, key=None, default_keys=("S",), option_hint="--key"):
    """(matrix, label) of a similarity file: as :func:`load_array`, except that an .npz in
    scipy.sparse.save_npz's layout (``prcl optimize --candidates`` writes one), with no key
    given and none of default_keys in it, comes back as a scipy.sparse.csc_matrix of its stored entries (SPEC 9:
    an entry not stored is never retrieved), never densified."""
    if check_readable(path) == ".npz":
        with NpzArrays(path) as z:
            if (key is None and not any(k in z for k in default_keys)
                    and is_sparse_layout(z)):
                C = _sparse_from(path, z)
                if C.dtype.kind not in "fiu":
                    what = "booleans: ground truth?" if C.dtype == bool else f"dtype {C.dtype}"
                    raise InputError(f"{path}: a sparse similarity matrix must hold real numbers, "
                                     f"got {what}")
                if not np.all(np.isfinite(C.data)):
                    raise InputError(f"{path}: the sparse matrix has non-finite stored values "
                                     "(NaN/inf)")
                return C.tocsc(), label(path, "sparse")
    return load_array(path, key, default_keys, option_hint)


def _sparse_ground_truth(G, lab):
    """A scipy.sparse ground truth as a boolean CSR matrix (stored zeros dropped); InputError
    naming lab and the first value that is not 0 / 1."""
    import scipy.sparse
    G = scipy.sparse.csr_matrix(G, copy=True)
    if G.dtype != bool:
        if G.dtype.kind not in "iuf":
            raise InputError(f"{lab}: ground truth must be boolean or 0/1, got dtype {G.dtype}")
        G.sum_duplicates()
        bad = np.flatnonzero(~np.isin(G.data, (0, 1)))
        if bad.size:
            i = int(np.searchsorted(G.indptr, bad[0], side="right") - 1)
            raise InputError(f"{lab}: ground truth must be boolean or 0/1, found "
                             f"{G.data[bad[0]].item()!r} at [{i}, {int(G.indices[bad[0]])}]")
        G = G.astype(bool)
    G.eliminate_zeros()
    G.sum_duplicates()
    return G


def _any_ground_truth(G, lab):
    import scipy.sparse
    return _sparse_ground_truth(G, lab) if scipy.sparse.issparse(G) else as_ground_truth(G, lab)


def _dense(G):
    import scipy.sparse
    return G.toarray() if scipy.sparse.issparse(G) else G


def load_ground_truth(path, hard_key="GThard", soft_key="GTsoft", dense=False):
    """(GThard, GTsoft or None) of a ground-truth file: the one reader of every command.

    * an .npz / .mat with GThard (or GT) and optional GTsoft (dense arrays; a MATLAB sparse
      matrix too);
    * ``prcl gt``'s sparse .npz (prcl.eval.ground_truth.save_ground_truth): GThard in
      scipy.sparse.save_npz's layout (``scipy.sparse.load_npz`` reads it), GTsoft's CSR arrays
      beside it as GTsoft_data / GTsoft_indices / GTsoft_indptr;
    * a single-matrix file (.npy, .csv, .txt) holding GThard.

    Values must be boolean or 0/1. A sparse file gives scipy.sparse.csr_matrix booleans, any
    other a numpy boolean array; ``dense=True`` makes both numpy arrays (M x N bytes each).
    Every problem is an InputError naming the file."""
    ext = check_readable(path)
    soft = None
    if ext in (".npz", ".mat"):
        with open_bundle(path) as arrays:
            if (hard_key not in arrays and "GT" not in arrays and ext == ".npz"
                    and is_sparse_layout(arrays)):
                hard = _sparse_ground_truth(_sparse_from(path, arrays), str(path))
                parts = [f"{soft_key}_{k}" for k in ("data", "indices", "indptr")]
                present = [k for k in parts if k in arrays]
                if present and len(present) < 3:
                    missing = ", ".join(k for k in parts if k not in arrays)
                    raise InputError(f"{path}: sparse GTsoft is incomplete (no {missing})")
                if present:
                    fmt = arrays[f"{soft_key}_format"] if f"{soft_key}_format" in arrays else "csr"
                    soft = _sparse_ground_truth(
                        _sparse_parts(path, fmt, arrays["shape"], *(arrays[k] for k in parts),
                                      prefix=f"{soft_key}_"), label(path, soft_key))
            else:
                k = _pick(path, {n: None for n in arrays}, None, (hard_key, "GT"), "")
                hard = _any_ground_truth(arrays[k], label(path, k))
                if soft_key in arrays:
                    soft = _any_ground_truth(arrays[soft_key], label(path, soft_key))
    else:
        A, lab = load_array(path)
        hard = as_ground_truth(A, lab)
    if soft is not None and soft.shape != hard.shape:
        raise InputError(f"{path}: GTsoft is {soft.shape[0]} x {soft.shape[1]} but GThard is "
                         f"{hard.shape[0]} x {hard.shape[1]}")
    if dense:
        hard, soft = _dense(hard), (None if soft is None else _dense(soft))
    return hard, soft
