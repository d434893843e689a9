"""Ground truth from positions or frame indices: GThard / GTsoft, M x N, rows = database.

* :func:`ground_truth` - GThard[i, j] = the database image i lies within ``radius`` metres
  (distance ``<=`` radius, the boundary counts) of query j; GTsoft likewise for
  ``soft_radius``. The radius search is a KD-tree (scipy.spatial.cKDTree), never a loop over
  all M x N pairs: the 25 m of gmberton/VPR-methods-evaluation (sklearn's
  ``radius_neighbors``, which also counts the boundary) is ``radius=25``.
* :func:`frames_ground_truth` - frame-indexed sequences (Nordland-style): GThard[i, j] =
  ``|i - (j + offset)| <= K``.
* :func:`read_positions` (prcl/eval/positions.py, re-exported here) - positions from a CSV with a header (``easting,northing`` in
  metres, or ``lat,lon`` in degrees, converted to UTM), or from image names in the
  ``@UTM_east@UTM_north@...`` form (a text file of names, or a CSV with a name column).

Dense or sparse: a result with more than :data:`DENSE_MAX_CELLS` cells (10^8, i.e. 100 MB
for one boolean matrix) is a ``scipy.sparse.csr_matrix`` of booleans; below it a numpy
boolean array (``sparse=True`` / ``False`` forces either). :func:`save_ground_truth` writes a
dense pair as the ``GThard`` / ``GTsoft`` arrays of an ``.npz`` (what ``prcl eval --gt``
reads); a sparse pair as scipy's own ``.npz`` layout for GThard (``scipy.sparse.load_npz``
reads it) with GTsoft's CSR arrays beside it (``GTsoft_data``, ``GTsoft_indices``,
``GTsoft_indptr``); :func:`load_ground_truth` reads both kinds back.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import scipy.sparse
from scipy.spatial import cKDTree

from .. import io
from ..errors import InputError
from .positions import (Positions, latlon_to_utm, parse_at_name, parse_zone,  # noqa: F401
                        read_position_pair, read_positions, transverse_mercator, utm_zone)

#: Above this many cells (M x N) the ground truth is sparse (scipy.sparse.csr_matrix): a dense
#: boolean M x N takes M * N bytes, 100 MB here, twice with GTsoft, and more in every
#: temporary of the metrics; the retrieval radius keeps a sparse one to a few entries a column.
DENSE_MAX_CELLS = 10 ** 8

# ------------------------------------------------------------------------------ ground truth


def _coordinates(P, name) -> np.ndarray:
    try:
        A = np.asarray(P, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name} cannot be read as numbers ({e})") from None
    if A.ndim == 1:
        A = A[:, None]
    if A.ndim != 2:
        raise InputError(f"{name} must be an n x d array of coordinates (n x 2: easting, "
                         f"northing), got shape {A.shape}")
    if A.shape[0] == 0 or A.shape[1] == 0:
        raise InputError(f"{name} is empty (shape {A.shape})")
    if not np.isfinite(A).all():
        i, j = np.argwhere(~np.isfinite(A))[0]
        raise InputError(f"{name} has a non-finite coordinate (NaN/inf): {A[i, j]} at [{i}, {j}]")
    return A


def _radius(r, name):
    if isinstance(r, bool):
        raise InputError(f"{name} must be a number of metres, got {r!r}")
    try:
        r = float(r)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number of metres, got {r!r}") from None
    if not (math.isfinite(r) and r >= 0):
        raise InputError(f"{name} must be finite and >= 0, got {r}")
    return r


def _want_sparse(sparse, M, N) -> bool:
    if sparse is None:
        return M * N > DENSE_MAX_CELLS
    return bool(sparse)


def _from_pairs(rows, cols, M, N, sparse):
    if sparse:
        data = np.ones(len(rows), dtype=bool)
        G = scipy.sparse.csr_matrix((data, (rows, cols)), shape=(M, N), dtype=bool)
        G.sum_duplicates()
        G.sort_indices()
        return G
    G = np.zeros((M, N), dtype=bool)
    G[rows, cols] = True
    return G


def ground_truth(db_pos, q_pos, radius=25.0, soft_radius=None, sparse=None):
    """(GThard, GTsoft) from positions: M x N booleans, rows = database images.

    db_pos (M x d) and q_pos (N x d): coordinates in metres (UTM easting, northing), arrays or
    :class:`Positions`. GThard[i, j] is True where ``||db_i - q_j|| <= radius`` (Euclidean;
    the boundary counts, as sklearn's radius_neighbors of VPR-methods-evaluation); GTsoft
    likewise for ``soft_radius`` (>= radius), or None without one. Found with one
    cKDTree radius search over the larger radius. ``sparse``: None = scipy.sparse.csr_matrix
    above :data:`DENSE_MAX_CELLS` cells, else numpy arrays; True / False force either.
    """
    D = _coordinates(db_pos, "db_pos")
    Q = _coordinates(q_pos, "q_pos")
    if D.shape[1] != Q.shape[1]:
        raise InputError(f"db_pos has {D.shape[1]} coordinate{'s' if D.shape[1] != 1 else ''} per "
                         f"point but q_pos {Q.shape[1]}")
    radius = _radius(radius, "radius")
    if soft_radius is not None:
        soft_radius = _radius(soft_radius, "soft_radius")
        if soft_radius < radius:
            raise InputError(f"soft_radius ({soft_radius:g}) must be >= radius ({radius:g}): "
                             "GTsoft holds GThard")
    M, N = len(D), len(Q)
    sp = _want_sparse(sparse, M, N)
    reach = radius if soft_radius is None else soft_radius
    pairs = cKDTree(D).sparse_distance_matrix(cKDTree(Q), reach, output_type="ndarray")
    rows, cols, dist = (np.asarray(pairs[k]) for k in ("i", "j", "v"))
    hard = dist <= radius
    GThard = _from_pairs(rows[hard], cols[hard], M, N, sp)
    GTsoft = None if soft_radius is None else _from_pairs(rows, cols, M, N, sp)
    return GThard, GTsoft


def _frames(M, N, K, offset, sparse):
    # row i matches the columns j with |i - offset - j| <= K
    lo = np.clip(np.arange(M, dtype=np.int64) - offset - K, 0, N)
    hi = np.clip(np.arange(M, dtype=np.int64) - offset + K + 1, 0, N)
    counts = np.maximum(hi - lo, 0)
    if sparse:
        indptr = np.concatenate([[0], np.cumsum(counts)])
        # row i's columns lo_i .. hi_i - 1, all rows at once: position in the row + lo_i
        indices = (np.arange(indptr[-1], dtype=np.int64) - np.repeat(indptr[:-1], counts)
                   + np.repeat(lo, counts))
        return scipy.sparse.csr_matrix((np.ones(len(indices), dtype=bool), indices, indptr),
                                       shape=(M, N))
    i = np.arange(M)[:, None]
    j = np.arange(N)[None, :]
    return np.abs(i - offset - j) <= K


def _count(value, name, minimum=0):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise InputError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def frames_ground_truth(M, N, K, offset=0, soft=None, sparse=None):
    """(GThard, GTsoft) of frame-indexed sequences: GThard[i, j] = ``|i - (j + offset)| <= K``
    (database frame i shows the place of query frame j + offset), GTsoft the same with
    ``soft`` frames (>= K) or None. M x N booleans; sparse as :func:`ground_truth`."""
    M = _count(M, "M", 1)
    N = _count(N, "N", 1)
    K = _count(K, "K")
    if isinstance(offset, bool) or not isinstance(offset, (int, np.integer)):
        raise InputError(f"offset must be an integer, got {offset!r}")
    offset = int(offset)
    if soft is not None:
        soft = _count(soft, "soft")
        if soft < K:
            raise InputError(f"soft ({soft}) must be >= K ({K}): GTsoft holds GThard")
    sp = _want_sparse(sparse, M, N)
    GThard = _frames(M, N, K, offset, sp)
    GTsoft = None if soft is None else _frames(M, N, soft, offset, sp)
    return GThard, GTsoft


# ------------------------------------------------------------------------------ files

_SPARSE_KEYS = ("data", "indices", "indptr")


def summary(GThard, GTsoft=None) -> dict:
    """Counts for a report: shape, true entries of each, queries with a hard match."""
    M, N = GThard.shape
    if scipy.sparse.issparse(GThard):
        hard = int(GThard.nnz)
        matched = int(np.count_nonzero(np.diff(GThard.tocsc().indptr)))
    else:
        hard = int(np.count_nonzero(GThard))
        matched = int(np.count_nonzero(GThard.any(axis=0)))
    out = {"M": M, "N": N, "hard": hard, "queries_matched": matched,
           "sparse": bool(scipy.sparse.issparse(GThard))}
    if GTsoft is not None:
        out["soft"] = int(GTsoft.nnz if scipy.sparse.issparse(GTsoft) else np.count_nonzero(GTsoft))
    return out


def save_ground_truth(path, GThard, GTsoft=None, facts=None) -> Path:
    """Write GThard (and GTsoft) to an .npz atomically. Dense: arrays ``GThard`` / ``GTsoft``
    (what ``prcl eval --gt`` and ``np.load`` read). Sparse (scipy.sparse): scipy's save_npz
    layout for GThard (``data``, ``indices``, ``indptr``, ``shape``, ``format``), GTsoft's
    CSR arrays as ``GTsoft_data`` / ``GTsoft_indices`` / ``GTsoft_indptr``. ``facts``: small
    numbers / strings stored beside them as 0-d arrays (None values left out)."""
    io.check_output(path, (".npz",))
    arrays = {}
    if scipy.sparse.issparse(GThard):
        H = scipy.sparse.csr_matrix(GThard, dtype=bool)
        arrays.update(data=H.data, indices=H.indices, indptr=H.indptr,
                      shape=np.array(H.shape, dtype=np.int64), format=np.array("csr"))
        if GTsoft is not None:
            Sf = scipy.sparse.csr_matrix(GTsoft, dtype=bool)
            arrays.update({f"GTsoft_{k}": getattr(Sf, k) for k in _SPARSE_KEYS})
    else:
        arrays["GThard"] = np.asarray(GThard, dtype=bool)
        if GTsoft is not None:
            if scipy.sparse.issparse(GTsoft):
                GTsoft = GTsoft.toarray()
            arrays["GTsoft"] = np.asarray(GTsoft, dtype=bool)
    for k, v in (facts or {}).items():
        if k in arrays or k.startswith("GT"):
            raise InputError(f"fact name {k!r} is reserved")
        if v is not None:                                   # an unset option is not a fact
            arrays[k] = np.array(v)
    return io.write_atomic(path, lambda f: np.savez_compressed(f, **arrays))


def load_ground_truth(path, dense=False):
    """(GThard, GTsoft or None) of a ground-truth file: :func:`prcl.io.load_ground_truth`, the
    one reader of every command (the sparse .npz of :func:`save_ground_truth` as
    scipy.sparse.csr_matrix booleans, dense GThard / GTsoft of .npz, .mat, .npy, .csv as numpy
    arrays; ``dense=True``: both as numpy arrays)."""
    return io.load_ground_truth(path, dense=dense)


__all__ = ["ground_truth", "frames_ground_truth", "read_positions", "read_position_pair",
           "Positions", "parse_at_name", "latlon_to_utm", "transverse_mercator", "utm_zone",
           "parse_zone", "save_ground_truth", "load_ground_truth", "summary", "DENSE_MAX_CELLS"]
