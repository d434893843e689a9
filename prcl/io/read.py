"""Reading dense matrices from files: ``.npy`` as a read-only memory map (never loaded twice),
``.npz`` (named arrays, opened once), ``.mat`` (scipy), ``.csv`` / ``.txt``; the array chosen
by key or by its default names, returned as stored, every problem an :class:`prcl.InputError`
whose message starts with the file name."""
from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from ..errors import InputError

READ_EXTENSIONS = (".npy", ".npz", ".mat", ".csv", ".txt")
WRITE_EXTENSIONS = (".npy", ".npz")
#: Keys scipy.io.loadmat adds that are not the user's arrays.
_MAT_META = ("__header__", "__version__", "__globals__")


def _ext(path) -> str:
    return Path(path).suffix.lower()


def label(path, key=None) -> str:
    """How a file (and the array inside it) is named in messages: ``data.npz[S_db]``."""
    return f"{path}[{key}]" if key is not None else str(path)


def check_readable(path) -> str:
    """The lower-case extension of path, or InputError if prcl cannot read that kind of file."""
    ext = _ext(path)
    if ext not in READ_EXTENSIONS:
        raise InputError(f"{path}: unsupported file type {ext or '(no extension)'!r}; "
                         f"use one of {', '.join(READ_EXTENSIONS)}")
    if not Path(path).is_file():
        raise InputError(f"{path}: no such file" if not Path(path).exists() else f"{path}: not a file")
    return ext


def _keys_text(keys) -> str:
    keys = sorted(keys)
    return ", ".join(keys) if keys else "none"


def _pick(path, arrays: dict, key, default_keys, option_hint):
    """Choose one array of a multi-array file.

    An explicit key must exist. Without one, the first of default_keys present is taken,
    else the only array of the file; anything else lists the keys present.
    """
    if key is not None:
        if key not in arrays:
            raise InputError(f"{path}: no array named {key!r} (keys present: {_keys_text(arrays)})")
        return key
    for k in default_keys:
        if k in arrays:
            return k
    if len(arrays) == 1:
        return next(iter(arrays))
    want = " or ".join(repr(k) for k in default_keys)
    hint = f"; choose one with {option_hint}" if option_hint else ""
    raise InputError(f"{path}: no array named {want} (keys present: {_keys_text(arrays)}){hint}")


class NpzArrays:
    """Lazy access to the arrays of an .npz file (each is read once, on first access)."""

    def __init__(self, path):
        self.path = path
        try:
            with open(path, "rb") as f:
                head = f.read(4)
        except OSError as e:
            raise InputError(f"{path}: cannot be read ({_reason(e)})") from None
        if head == b"\x93NUM":
            raise InputError(f"{path}: not an .npz archive (it holds a single array; rename it to .npy)")
        if head[:2] != b"PK":
            raise InputError(f"{path}: not an .npz file (no zip header"
                             + ("; the file is empty)" if not head else ")"))
        if not zipfile.is_zipfile(path):
            raise InputError(f"{path}: not a readable .npz file (corrupt or truncated zip archive)")
        try:
            self._z = np.load(path, allow_pickle=False)
        except Exception as e:
            raise InputError(f"{path}: not a readable .npz file ({_reason(e)})") from None
        if not isinstance(self._z, np.lib.npyio.NpzFile):
            raise InputError(f"{path}: not an .npz archive (it holds a single array; rename it to .npy)")
        self._cache = {}

    def keys(self):
        return list(self._z.files)

    def __contains__(self, key):
        return key in self._z.files

    def __iter__(self):
        return iter(self._z.files)

    def __len__(self):
        return len(self._z.files)

    def __getitem__(self, key):
        if key not in self._cache:
            try:
                self._cache[key] = self._z[key]
            except ValueError as e:
                if "allow_pickle" in str(e):
                    raise InputError(f"{label(self.path, key)}: holds Python objects, not numbers "
                                     "(pickled arrays are not loaded)") from None
                raise InputError(f"{label(self.path, key)}: cannot be read ({_reason(e)})") from None
            except Exception as e:
                raise InputError(f"{label(self.path, key)}: cannot be read ({_reason(e)})") from None
        return self._cache[key]

    def close(self):
        self._z.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class MatArrays(dict):
    """The arrays of a .mat file (scipy.io.loadmat reads them all at once); closes like NpzArrays."""

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _reason(e: BaseException) -> str:
    text = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _npy_header(path):
    """(shape, dtype) from the .npy header, or InputError saying what is wrong with the file."""
    fmt = np.lib.format
    try:
        with open(path, "rb") as f:
            head = f.read(6)
            if head != b"\x93NUMPY":
                raise InputError(f"{path}: not a .npy file (no NumPy header"
                                 + ("; the file is empty)" if not head else ")"))
            f.seek(0)
            version = fmt.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = fmt.read_array_header_1_0(f)
            else:
                shape, fortran, dtype = fmt.read_array_header_2_0(f)
            offset = f.tell()
    except InputError:
        raise
    except Exception as e:
        raise InputError(f"{path}: not a readable .npy file (corrupt header: {_reason(e)})") from None
    if dtype.hasobject:
        raise InputError(f"{path}: holds Python objects, not numbers (dtype {dtype}); pickled "
                         "arrays are not loaded")
    need = offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    size = os.path.getsize(path)
    if size < need:
        raise InputError(f"{path}: truncated .npy file ({size} bytes, the header promises {need})")
    return shape, dtype


def _load_npy(path):
    _npy_header(path)
    try:
        A = np.load(path, mmap_mode="r", allow_pickle=False)
    except Exception as e:
        raise InputError(f"{path}: not a readable .npy file ({_reason(e)})") from None
    return A


def _load_mat(path) -> dict:
    try:
        import scipy.io
    except ImportError:
        raise InputError(f"{path}: reading .mat files needs scipy (a prcl dependency): pip install scipy") from None
    try:
        d = scipy.io.loadmat(path)
    except NotImplementedError:
        raise InputError(f"{path}: MATLAB v7.3 (HDF5) files are not supported; save with "
                         "-v7 in MATLAB or convert to .npy") from None
    except Exception as e:
        raise InputError(f"{path}: not a readable .mat file ({_reason(e)})") from None
    return MatArrays((k, v) for k, v in d.items() if k not in _MAT_META)


def _load_text(path) -> np.ndarray:
    try:
        with open(path, "r", encoding="utf-8-sig") as f:
            first = ""
            for line in f:
                if line.strip() and not line.lstrip().startswith("#"):
                    first = line
                    break
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot be read as text ({_reason(e)})") from None
    if not first:
        raise InputError(f"{path}: is empty (no numbers)")
    delimiter = next((d for d in (",", ";", "\t") if d in first), None)
    try:
        A = np.loadtxt(path, delimiter=delimiter, dtype=np.float64, ndmin=2, encoding="utf-8-sig")
    except ValueError as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
        if "convert" in msg:
            raise InputError(f"{path}: non-numeric value ({msg})") from None
        raise InputError(f"{path}: not a numeric table ({msg or type(e).__name__})") from None
    except Exception as e:
        raise InputError(f"{path}: cannot be read ({_reason(e)})") from None
    return A


def load_array(path, key=None, default_keys=("S",), option_hint="--key"):
    """Read one array from path; returns (array, label) where label names file and key.

    ``.npy`` gives a read-only memmap; ``.npz`` / ``.mat`` choose the array by key (see
    :func:`_pick`); text files give float64. The array is returned as stored: dtype and
    dimensionality are checked by the caller (prcl's own checks name the problem).
    """
    ext = check_readable(path)
    if ext in (".npz", ".mat"):
        with open_bundle(path) as bundle:            # the chosen array is read before closing
            return pick_array(bundle, path, key, default_keys, option_hint)
    if key is not None:
        raise InputError(f"{path}: a {ext} file holds one matrix; {option_hint} applies to .npz and .mat")
    if ext == ".npy":
        return _load_npy(path), str(path)
    return _load_text(path), str(path)


def pick_array(bundle, path, key=None, default_keys=("S",), option_hint="--key"):
    """(array, label) of one array of an opened .npz/.mat bundle (see :func:`open_bundle`)."""
    k = _pick(path, {n: None for n in bundle}, key, default_keys, option_hint)
    return bundle[k], label(path, k)


def open_bundle(path):
    """The named arrays of an .npz or .mat file as a mapping (lazy for .npz), else None.
    Close it (``with open_bundle(p) as b:`` or ``b.close()``) once the arrays are read."""
    ext = check_readable(path)
    if ext == ".npz":
        return NpzArrays(path)
    if ext == ".mat":
        return _load_mat(path)
    return None


#: The arrays of scipy.sparse.save_npz's layout (what prcl optimize --candidates and prcl gt's
#: sparse form write): a CSR or CSC matrix.
