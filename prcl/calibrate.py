"""Calibrated answers (SPEC.md section 11): each query's column of a result divided by its
largest value, so that one threshold means the same in every column.

SPEC 6's metric thresholds the whole matrix, so answers must be comparable across queries;
ICM's are not (a night query's column sits lower than a day query's). ``calibrate="max"``
divides every column by its largest value where that is positive (a column whose largest value
is not positive, or below float32's smallest normal number, stays as it is); for a candidate
result (:class:`prcl.SparseResult`) the largest *stored* value of the column, and entries not
stored stay unstored. No column's order changes and no ground truth is read. ``"none"`` is the
result as sections 2-4 and 9 define it. The online mode's answers use the same rule
(prcl.reference.online.calibrate_answer). Baselines are never calibrated.
"""
from __future__ import annotations

import numpy as np

from .errors import InputError

#: Params.calibrate's values (SPEC 11).
CALIBRATE = ("max", "none")
_TINY = float(np.finfo(np.float32).tiny)


def column_scale(maxima) -> np.ndarray:
    """The divisor of each column: its largest value where that is finite and >= float32's
    smallest normal number, else 1 (the column stays as it is)."""
    m = np.asarray(maxima, dtype=np.float64)
    return np.where(np.isfinite(m) & (m >= _TINY), m, 1.0)


def calibrate_dense(P, how: str = "max") -> np.ndarray:
    """An M x N result with every column divided by its largest value (SPEC 11), float32; the
    division in float64. ``how="none"`` returns P unchanged."""
    _check(how)
    P = np.asarray(P)
    if how == "none" or P.size == 0:
        return P
    out = P.astype(np.float64) / column_scale(P.max(axis=0))[None, :]
    return out.astype(np.float32)


def sparse_column_maxima(indptr, values) -> np.ndarray:
    """The largest stored value of each column of a CSC layout (-inf for an empty column)."""
    indptr = np.asarray(indptr, dtype=np.int64)
    values = np.asarray(values)
    N = indptr.size - 1
    out = np.full(N, -np.inf)
    counts = np.diff(indptr)
    nz = counts > 0
    if values.size:
        out[nz] = np.maximum.reduceat(values.astype(np.float64), indptr[:-1][nz])
    return out


def calibrate_sparse_values(indptr, values, how: str = "max") -> np.ndarray:
    """The stored values of a CSC result with each column divided by its largest stored value
    (SPEC 11), float32."""
    _check(how)
    values = np.asarray(values)
    if how == "none" or values.size == 0:
        return values
    scale = column_scale(sparse_column_maxima(indptr, values))
    per_entry = np.repeat(scale, np.diff(np.asarray(indptr, dtype=np.int64)))
    return (values.astype(np.float64) / per_entry).astype(np.float32)


def column_maxima(result) -> np.ndarray:
    """The largest value of each query's column of a Result (dense) or SparseResult (stored)."""
    if hasattr(result, "indptr"):
        return sparse_column_maxima(result.indptr, result.values)
    return np.asarray(result.S).max(axis=0).astype(np.float64)


def calibrate_result(result, how: str):
    """The Result / SparseResult with its answers calibrated in place (SPEC 11); records
    ``calibrate`` in result.params. Returns the result."""
    _check(how)
    if how == "max":
        if hasattr(result, "indptr"):
            result.values = calibrate_sparse_values(result.indptr, result.values, how)
        else:
            result.S = calibrate_dense(result.S, how)
    if isinstance(getattr(result, "params", None), dict):
        result.params["calibrate"] = how
    return result


def _check(how):
    if how not in CALIBRATE:
        raise InputError(f"calibrate must be one of {', '.join(CALIBRATE)}, got {how!r}")
