"""A database map's one-time preparation for prcl.Online, computed once and shared by many
streams (``prcl.Online.prepare(X_db, path=...)``): the L2-normalised X_db, the range of
X_db X_db^T (SPEC 1's normalisation of D: one pass over every pair, O(M^2 d), 154 s at 100k),
the two O(M d) row sums the database factors come from (prcl.icm.factors.row_moments) and,
for the candidate mode, G = X^T X with X^T 1 (O(M d^2)). Saved in prcl.persist's format with
the fingerprint of the map it belongs to; reading it for another map is an InputError. The
file holds the normalised X_db too, read back memory-mapped (checked by its CRC-32, never
copied on the host), so that a robot's restart makes no pass over X_db but the upload."""
from __future__ import annotations

import os

import numpy as np

from .. import persist
from ..errors import InputError
from ..icm.factors import gram_range, row_moments
from ..validate import l2_normalize_rows
from .candidates import gram_matrix

KIND = "map preparation"


class MapPrep:
    """X_db (M x d) prepared for prcl.Online: ``X`` (float32, rows L2-normalised),
    ``fingerprint`` (prcl.persist.fingerprint of the X_db given), :meth:`gram` (X X^T's
    (min, max)), :meth:`moments` (row_moments(X)) and :meth:`gram_matrix` ((X^T X, X^T 1)),
    each computed at its first use unless given (``X``: the normalised rows, read back)."""

    def __init__(self, X_db, gram=None, G=None, fingerprint=None, X=None, moments=None):
        self.fingerprint = fingerprint or persist.fingerprint(X_db)
        self.X = l2_normalize_rows(X_db, "X_db") if X is None else X
        if self.X.shape[0] < 2:
            raise InputError("X_db needs M >= 2 descriptors (the database factors divide by M - 1)")
        self._gram = None if gram is None else (float(gram[0]), float(gram[1]))
        self._G = G
        self._moments = moments

    def moments(self):
        """(diag(X X^T), X X^T 1) in float64 (prcl.icm.factors.Side's factors)."""
        if self._moments is None:
            self._moments = row_moments(self.X)
        return self._moments

    def gram(self):
        """(min, max) of X X^T (None where d > M: prcl.icm.descriptors.Side reduces X first)."""
        M, d = self.X.shape
        if self._gram is None and d <= M:
            self._gram = gram_range(self.X)
        return self._gram

    def gram_matrix(self):
        """(X^T X, X^T 1) in float64 (the candidate mode's G)."""
        if self._G is None:
            self._G = gram_matrix(self.X)
        return self._G

    def state(self, with_X: bool = False):
        """(meta, arrays) of what has been computed, for a file (``with_X``: the normalised
        X too, as the map preparation's own file holds it; a stream's state does not)."""
        arrays = {}
        if self._G is not None:
            arrays = {"G": self._G[0], "xsum": self._G[1]}
        if self._moments is not None:
            arrays.update(diag=self._moments[0], xdot=self._moments[1])
        if with_X:
            arrays["X"] = self.X
        return {"fingerprint": self.fingerprint, "gram": self._gram}, arrays

    @classmethod
    def from_state(cls, X_db, meta, arrays, what):
        """The MapPrep of X_db from a saved state; InputError where it was saved for another map."""
        now = persist.fingerprint(X_db)
        if now != meta["fingerprint"]:
            diff = "; ".join(persist.differences(meta["fingerprint"], now))
            raise InputError(f"{what} was saved for another X_db ({diff})")
        M, d = now["shape"]
        X = arrays.get("X")
        if X is not None and (X.shape != (M, d) or X.dtype != np.float32):
            raise InputError(f"{what} is damaged: its X is {X.dtype} {X.shape}, not float32 "
                             f"({M}, {d})")
        moments = None
        if "diag" in arrays and "xdot" in arrays:
            moments = (arrays["diag"], arrays["xdot"])
            if any(m.shape != (M,) or m.dtype != np.float64 for m in moments):
                raise InputError(f"{what} is damaged: its row sums are not {M} float64 values")
        G = (arrays["G"], arrays["xsum"]) if "G" in arrays else None
        return cls(X_db, gram=meta["gram"], G=G, fingerprint=now, X=X, moments=moments)

    def save(self, path):
        meta, arrays = self.state(with_X=True)
        persist.save(path, KIND, meta, arrays)

    @classmethod
    def prepare(cls, X_db, path=None, candidates=False) -> "MapPrep":
        """Read the preparation of X_db from ``path`` (an InputError where the file holds
        another map's) or compute it, and write it there where it was not there (or lacked
        the candidate mode's G)."""
        if isinstance(X_db, MapPrep):
            raise InputError("X_db is prepared already")
        if path is not None and os.path.exists(path):
            meta, arrays = persist.load(path, KIND, "the map preparation", mmap=True)
            prep = cls.from_state(X_db, meta, arrays, f"the map preparation {path}")
            complete = "X" in arrays and prep._moments is not None
            if complete and (not candidates or prep._G is not None):
                return prep
        else:
            prep = cls(X_db)
            prep.gram()
        prep.moments()
        if candidates:
            prep.gram_matrix()
        if path is not None:
            prep.save(path)
        return prep

    def __repr__(self):
        M, d = self.X.shape
        return f"MapPrep(X_db {M} x {d}, gram={self._gram}, G={'yes' if self._G else 'no'})"


__all__ = ["MapPrep"]
