"""Global descriptors from HDF5 files in hloc's layout (cvg/Hierarchical-Localization).

hloc's extract_features writes one group per image, named by the image's relative path
(``db/0001.jpg``: nested groups where the name has '/'), holding the dataset
``global_descriptor`` (d values, float32 or float16 with ``as_half``). Its
pairs_from_retrieval picks the database and query images by a name prefix (``db/``,
``query/``) or by a list file. :func:`read_descriptors` reads them as an n x d float32 matrix.

Order: by name (Python's string order: ``img10`` sorts before ``img2``, so unpadded frame
numbers need a list) unless ``names`` gives it. h5py is an optional dependency
(``pip install 'prcl[h5]'``), imported only here, on the first read.
"""
from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from .errors import InputError
from .pairs import read_names

GLOBAL_DESCRIPTOR = "global_descriptor"
H5_INSTALL = "pip install 'prcl[h5]'"


class NameOrderWarning(UserWarning):
    """Names sorted as text put numbered frames out of their numeric order."""


def _h5py():
    try:
        import h5py                     # optional heavy dependency: imported on first use
    except ImportError:
        raise InputError(f"reading HDF5 descriptors needs h5py: {H5_INSTALL}") from None
    return h5py


def _open(path):
    h5py = _h5py()
    p = Path(path)
    if not p.exists():
        raise InputError(f"{path}: no such file")
    if not p.is_file():
        raise InputError(f"{path}: not a file")
    try:
        return h5py.File(str(path), "r")
    except OSError as e:
        text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"{path}: not a readable HDF5 file ({text})") from None


def list_names(path, dataset: str = GLOBAL_DESCRIPTOR) -> list:
    """The names of the groups of an HDF5 file that hold ``dataset`` (hloc's list_h5_names,
    restricted to that dataset), sorted."""
    with _open(path) as f:
        return sorted(_names_in(f, dataset))


def _names_in(f, dataset):
    h5py = _h5py()
    names = []

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset) and name.rsplit("/", 1)[-1] == dataset:
            names.append(obj.parent.name.strip("/"))
    f.visititems(visit)
    return names


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _check_order(path, names):
    try:
        natural = sorted(names, key=_natural_key)
    except TypeError:                    # mixed digit / text parts at one place: no order
        return
    if natural != names:
        i = next(i for i, (a, b) in enumerate(zip(names, natural)) if a != b)
        warnings.warn(f"{path}: names in text order put {names[i]!r} before {natural[i]!r} "
                      "(unpadded numbers); a sequence needs its order: give the names in a list "
                      "(names= / --db-names / --q-names)", NameOrderWarning, stacklevel=3)


def _preview(names, limit=5) -> str:
    shown = ", ".join(repr(n) for n in names[:limit])
    return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "") if names else "none"


def read_descriptors(path, prefix: str = "", names=None, dataset: str = GLOBAL_DESCRIPTOR):
    """(X, names): the descriptors of the images of one side as an n x d float32 matrix (rows
    in the order of names) and their names.

    prefix: the images whose group name starts with it (hloc's ``db_prefix`` / ``query_prefix``,
    e.g. ``'db/'``; '' = every image with a ``dataset``), sorted by name. names: the group
    names in the order wanted (a list, or the path of a list file, :func:`prcl.pairs.read_names`);
    every one must exist. Not both. Errors are one-line InputErrors naming the file and the
    missing group.
    """
    if names is not None and prefix:
        raise InputError(f"{path}: give either a name prefix ({prefix!r}) or a list of names, not both")
    if isinstance(names, (str, Path)):
        names = read_names(names)
    with _open(path) as f:
        if names is None:
            found = sorted(n for n in _names_in(f, dataset) if n.startswith(prefix or ""))
            if not found:
                groups = sorted(_names_in(f, dataset))
                what = f"starting with {prefix!r} " if prefix else ""
                raise InputError(f"{path}: no group {what}holds a {dataset!r} dataset (groups with "
                                 f"one: {_preview(groups)})")
            names = found
            _check_order(path, names)
        else:
            names = [str(n) for n in names]
            if not names:
                raise InputError(f"{path}: the list of names is empty")
            if len(set(names)) != len(names):
                dup = next(n for i, n in enumerate(names) if n in names[:i])
                raise InputError(f"{path}: the name {dup!r} is listed twice")
        rows, d = [], None
        for n in names:
            key = n.strip("/")
            if key not in f:
                raise InputError(f"{path}: no group {n!r}")
            grp = f[key]
            if not hasattr(grp, "keys") or dataset not in grp:
                raise InputError(f"{path}: group {n!r} has no {dataset!r} dataset")
            v = np.asarray(grp[dataset][()])
            if v.dtype.kind not in "fiu":
                raise InputError(f"{path}: {n}/{dataset} holds {v.dtype}, not numbers")
            v = v.reshape(-1) if v.ndim == 2 and 1 in v.shape else v
            if v.ndim != 1 or v.size == 0:
                raise InputError(f"{path}: {n}/{dataset} must be a vector, got shape {v.shape}")
            if d is None:
                d = v.size
            elif v.size != d:
                raise InputError(f"{path}: {n}/{dataset} has {v.size} values, {names[0]!r} {d}")
            rows.append(v)
    X = np.stack(rows).astype(np.float32)
    if not np.isfinite(X).all():
        i = int(np.flatnonzero(~np.isfinite(X).all(axis=1))[0])
        raise InputError(f"{path}: {names[i]}/{dataset} has non-finite values (NaN/inf)")
    return X, list(names)


__all__ = ["read_descriptors", "list_names", "GLOBAL_DESCRIPTOR", "H5_INSTALL", "NameOrderWarning"]
