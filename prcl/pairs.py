"""Retrieval lists from a similarity matrix: each query's top-K database images.

* :func:`top_k` - the K most similar database images (rows) of every query (column), best
  first; equal similarities go to the lower database index.
* :func:`sparse_top_k` - the same among the stored entries of a scipy.sparse S (a candidate
  run's result, SPEC 9: an entry not stored is never retrieved); a query with fewer than K
  stored entries has what it has.
* :func:`write_pairs` - hloc's pairs file (cvg/Hierarchical-Localization,
  ``pairs_from_retrieval``): one ``query_name db_name`` line per retrieved pair, each query's
  K pairs best first, queries in order.
* :func:`write_matches` - the same as a CSV table: ``query,rank,database,score`` and
  ``correct`` (1/0) where ground truth is given.
* :func:`read_names` - a list file of image names (hloc's ``parse_image_list``: one name per
  line, the first whitespace-separated field; blank lines and '#' lines skipped).

write_pairs and write_matches take S dense (numpy, memmap) or scipy.sparse (then
:func:`sparse_top_k`; never densified). Names default to the indices ("0", "1", ...). Every output is written atomically
(prcl.io.write_atomic): a failed write leaves no half-written file.
"""
from __future__ import annotations

import csv
import io as _stdio
from pathlib import Path

import numpy as np
import scipy.sparse

from . import io
from .errors import InputError
from .validate import as_ground_truth, as_matrix, min_max_finite

#: Columns of S handled at once by top_k (bounds the float64 copy and the index temporaries).
BLOCK_COLS = 256


def _k(k) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise InputError(f"k must be a positive integer, got {k!r}")
    return int(k)


def _block_top_k(B: np.ndarray, k: int) -> np.ndarray:
    """k x b row indices of the k largest values of every column of B, best first, ties to
    the lower row."""
    M = B.shape[0]
    if k >= M:
        return np.argsort(-B, axis=0, kind="stable")
    neg = -B
    part = np.argpartition(neg, k - 1, axis=0)[:k]                  # a top-k set, ties arbitrary
    vals = np.take_along_axis(B, part, axis=0)
    kth = vals.min(axis=0)                                          # the k-th largest value
    # the set is right unless the k-th value is tied beyond the set: then the lowest rows of the
    # tie must be in it; such columns (rare for real scores) are sorted in full
    n_tied = np.count_nonzero(B == kth, axis=0)
    n_taken = np.count_nonzero(vals == kth, axis=0)
    bad = np.flatnonzero(n_tied != n_taken)
    if bad.size:
        part[:, bad] = np.argsort(neg[:, bad], axis=0, kind="stable")[:k]
        vals[:, bad] = np.take_along_axis(B[:, bad], part[:, bad], axis=0)
    order = np.lexsort((part, -vals), axis=0)                        # score down, then row up
    return np.take_along_axis(part, order, axis=0)


def top_k(S, k: int, return_scores: bool = False):
    """The k most similar database images of every query: an N x k int64 array, row j =
    query j's database indices best first (k is cut to M). Equal similarities go to the lower
    database index. With return_scores, also the N x k scores S[idx, j] (float64).

    S: dense M x N (rows = database, columns = queries; numpy array or memmap, read in blocks
    of columns); it must be finite.
    """
    k = _k(k)
    if scipy.sparse.issparse(S):
        raise InputError("S: top_k needs a dense matrix (got a scipy.sparse matrix); use "
                         "S.toarray() where it fits")
    S = as_matrix(S, "S")
    min_max_finite(S, "S")
    M, N = S.shape
    k = min(k, M)
    idx = np.empty((N, k), dtype=np.int64)
    scores = np.empty((N, k), dtype=np.float64) if return_scores else None
    for c0 in range(0, N, BLOCK_COLS):
        c1 = min(N, c0 + BLOCK_COLS)
        B = np.asarray(S[:, c0:c1], dtype=np.float64)
        rows = _block_top_k(B, k)
        idx[c0:c1] = rows.T
        if return_scores:
            scores[c0:c1] = np.take_along_axis(B, rows, axis=0).T
    return (idx, scores) if return_scores else idx


def sparse_top_k(S, k: int):
    """The k best stored entries of every query of a scipy.sparse S (M x N, rows = database):
    (indptr, rows, scores) in CSC form, query j's database indices ``rows[indptr[j]:indptr[j +
    1]]`` best first and their scores (float64) beside them; min(k, entries stored in column j)
    of them, so a query with fewer than k stored entries lists all it has (none: an empty
    range). Order as :func:`top_k`: score down, equal scores to the lower database index;
    duplicate entries are summed (as scipy does); stored values must be finite."""
    k = _k(k)
    if not scipy.sparse.issparse(S):
        raise InputError(f"S: sparse_top_k needs a scipy.sparse matrix, got {type(S).__name__}")
    C = scipy.sparse.csc_matrix(S, copy=True)
    if C.dtype.kind not in "fiu":
        raise InputError(f"S must hold real numbers, got dtype {C.dtype}")
    C.sum_duplicates()
    vals = np.asarray(C.data, dtype=np.float64)
    if not np.all(np.isfinite(vals)):
        bad = int(np.count_nonzero(~np.isfinite(vals)))
        raise InputError(f"S has {bad} non-finite stored value{'s' if bad > 1 else ''} (NaN/inf)")
    rows = C.indices.astype(np.int64)
    counts = np.diff(C.indptr).astype(np.int64)
    cols = np.repeat(np.arange(C.shape[1], dtype=np.int64), counts)
    order = np.lexsort((rows, -vals, cols))              # by query, score down, then row up
    rank = np.arange(order.size, dtype=np.int64) - np.repeat(C.indptr[:-1].astype(np.int64), counts)
    keep = order[rank < k]
    indptr = np.concatenate([[0], np.cumsum(np.minimum(counts, k))]).astype(np.int64)
    return indptr, rows[keep], vals[keep]


def _ranked(S, k):
    """(indptr, rows, scores) of every query's retrieved list: top_k of a dense S (k cut to M),
    sparse_top_k of a scipy.sparse one."""
    if scipy.sparse.issparse(S):
        return sparse_top_k(S, k)
    idx, scores = top_k(S, k, return_scores=True)
    N, kk = idx.shape
    return np.arange(0, N * kk + 1, kk, dtype=np.int64), idx.ravel(), scores.ravel()


def short_queries(S, k: int) -> int:
    """How many queries of a scipy.sparse S store fewer than k entries (0 for a dense S with
    k <= M): those whose pairs / matches list fewer than k database images."""
    if not scipy.sparse.issparse(S):
        return int(_shape(S)[1]) if k > _shape(S)[0] else 0
    C = scipy.sparse.csc_matrix(S, copy=True)
    C.sum_duplicates()
    return int(np.count_nonzero(np.diff(C.indptr) < k))


def read_names(path) -> list:
    """Image names from a list file, in its order (hloc's parse_image_list: the first
    whitespace-separated field of each line; blank and '#' lines skipped); InputError if
    it holds none or a name twice."""
    try:
        with open(path, "r", encoding="utf-8-sig") as f:
            lines = f.read().splitlines()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot be read as text ({type(e).__name__}: {e})") from None
    names = [ln.split()[0] for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]
    if not names:
        raise InputError(f"{path}: holds no image names")
    seen = {}
    for i, n in enumerate(names):
        if n in seen:
            raise InputError(f"{path}: the name {n!r} occurs twice")
        seen[n] = i
    return names


def check_names(names, count: int, what: str, for_pairs: bool = False) -> list:
    """names as a list of str of length count (None: the indices "0".."count-1"); InputError
    naming ``what`` (e.g. 'database names') otherwise. for_pairs: no whitespace in a name
    (a pairs line is split at whitespace)."""
    if names is None:
        return [str(i) for i in range(count)]
    names = [str(n) for n in names]
    if len(names) != count:
        raise InputError(f"{what}: {len(names)} names for {count} images")
    if for_pairs:
        for n in names:
            if not n or any(c.isspace() for c in n):
                raise InputError(f"{what}: {n!r} is empty or holds whitespace, which a pairs "
                                 "file (name0 name1 per line) cannot carry")
    return names


def _shape(S):
    if scipy.sparse.issparse(S):
        return S.shape
    return as_matrix(S, "S").shape


def write_pairs(path, S, k: int, db_names=None, q_names=None) -> Path:
    """hloc's retrieval pairs file: for each query in order, its k best database images as
    ``query_name db_name`` lines, best first (hloc's pairs_from_retrieval; names default to
    the indices). S dense, or scipy.sparse: then only stored entries are listed, so a query
    with fewer than k lists what it has (:func:`sparse_top_k`). Atomic; returns the path."""
    io.check_output(path, (".txt",))
    M, N = _shape(S)
    db_names = check_names(db_names, M, "database names", for_pairs=True)
    q_names = check_names(q_names, N, "query names", for_pairs=True)
    indptr, idx, _ = _ranked(S, k)
    text = "".join(f"{q_names[j]} {db_names[i]}\n" for j in range(N)
                   for i in idx[indptr[j]:indptr[j + 1]])
    return io.write_atomic(path, lambda f: f.write(text.encode("utf-8")))


def _lookup(G, rows, cols) -> np.ndarray:
    """G[rows, cols] as a boolean array, G dense or scipy.sparse."""
    if scipy.sparse.issparse(G):
        return np.asarray(scipy.sparse.csr_matrix(G)[rows, cols]).ravel().astype(bool)
    return np.asarray(G[rows, cols], dtype=bool)


def _score_text(dtype):
    fmt = "%.9g" if np.dtype(dtype).itemsize <= 4 else "%.17g"
    return lambda v: fmt % v


def write_matches(path, S, k: int, db_names=None, q_names=None, GThard=None) -> Path:
    """A CSV of each query's k best database images: ``query,rank,database,score`` (rank 1 =
    best; the score as stored, float32 in 9 digits) and ``correct`` (1 where GThard marks the
    pair, else 0) when GThard (M x N, dense or scipy.sparse) is given. S dense or
    scipy.sparse (only stored entries, as :func:`write_pairs`). Atomic."""
    io.check_output(path, (".csv",))
    M, N = _shape(S)
    db_names = check_names(db_names, M, "database names")
    q_names = check_names(q_names, N, "query names")
    if GThard is not None:
        if scipy.sparse.issparse(GThard):
            if GThard.shape != (M, N):
                raise InputError(f"GThard must have the shape of S {(M, N)}, got {GThard.shape}")
        else:
            GThard = as_ground_truth(GThard, "GThard", (M, N))
    indptr, idx, scores = _ranked(S, k)
    dtype = getattr(S, "dtype", np.float64)
    text = _score_text(dtype)
    counts = np.diff(indptr)
    correct = None
    if GThard is not None:
        correct = _lookup(GThard, idx, np.repeat(np.arange(N), counts))
    buf = _stdio.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["query", "rank", "database", "score"] + (["correct"] if correct is not None else []))
    for j in range(N):
        for r, e in enumerate(range(indptr[j], indptr[j + 1])):
            row = [q_names[j], r + 1, db_names[idx[e]], text(scores[e])]
            if correct is not None:
                row.append(int(correct[e]))
            w.writerow(row)
    data = buf.getvalue().encode("utf-8")
    return io.write_atomic(path, lambda f: f.write(data))


__all__ = ["top_k", "sparse_top_k", "short_queries", "write_pairs", "write_matches", "read_names", "check_names", "BLOCK_COLS"]
