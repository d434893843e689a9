"""Reading matrices from files and writing results atomically.

Readers return the stored array without converting it: a ``.npy`` file comes back as a
read-only memory map (``np.load(mmap_mode='r')``), so a large input is never loaded twice;
the one float32 conversion happens inside :func:`prcl.optimize` (block by block).
Every problem becomes an :class:`prcl.InputError` whose message starts with the file name.

Supported inputs: ``.npy``, ``.npz`` (named arrays), ``.mat`` (needs scipy, extra ``mat``),
``.csv`` / ``.txt`` (numbers separated by commas, semicolons, tabs or spaces); an ``.npz`` in
scipy.sparse.save_npz's layout is a sparse matrix (:func:`load_similarity`: a candidate run's
result; :func:`load_ground_truth`: ``prcl gt``'s sparse ground truth), read as stored.
Supported outputs: ``.npy`` (the matrix) and ``.npz`` (the matrix ``S`` plus named facts).
"""
from __future__ import annotations

import json
from importlib import resources
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from .errors import InputError
from .validate import as_ground_truth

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


# ----------------------------------------------------------------------------------------
# Output


def check_output(path, extensions=WRITE_EXTENSIONS) -> Path:
    """Fail before any work if path cannot be written: unsupported extension, missing or
    unwritable folder, or a folder in the way. Returns the path."""
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in extensions:
        raise InputError(f"{path}: unsupported output type {ext or '(no extension)'!r}; "
                         f"use {' or '.join(extensions)}")
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.exists():
        raise InputError(f"{path}: the output folder {str(folder)!r} does not exist")
    if not folder.is_dir():
        raise InputError(f"{path}: {str(folder)!r} is not a folder")
    if p.is_dir():
        raise InputError(f"{path}: is a folder, not a file name")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"{path}: the output folder {str(folder)!r} is not writable")
    return p


def _umask() -> int:
    """The process umask, read without changing it (os.umask would, process-wide)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


def write_atomic(path, write) -> Path:
    """Call write(fileobj) on a temporary file in path's folder, then os.replace it onto path.

    A failed or interrupted write (any exception, KeyboardInterrupt included) removes the
    temporary file and leaves an existing file at path untouched.
    """
    p = Path(path)
    folder = p.parent if str(p.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".part", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())          # mkstemp makes 0600; give the usual mode
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return p


def _fact_array(value):
    if isinstance(value, (bool, np.bool_)):
        return np.array(bool(value))
    if isinstance(value, (int, float, np.integer, np.floating)):
        return np.array(value)
    if value is None:
        return np.array("None")
    return np.array(str(value))


def save_matrix(path, S, facts: dict | None = None) -> Path:
    """Write S (float32) to path atomically: ``.npy`` holds S alone; ``.npz`` holds ``S``,
    each fact as its own 0-d array, and ``facts_json`` with all facts as one JSON string."""
    check_output(path)
    S = np.ascontiguousarray(S, dtype=np.float32)
    ext = Path(path).suffix.lower()
    if ext == ".npy":
        return write_atomic(path, lambda f: np.save(f, S, allow_pickle=False))
    facts = dict(facts or {})
    arrays = {"S": S}
    for k, v in facts.items():
        if k in ("S", "facts_json"):
            raise InputError(f"fact name {k!r} is reserved")
        arrays[k] = _fact_array(v)
    arrays["facts_json"] = np.array(json.dumps(facts, sort_keys=True, default=str))
    return write_atomic(path, lambda f: np.savez(f, **arrays))


def read_facts(path) -> dict:
    """The facts of an .npz written by :func:`save_matrix` (from its ``facts_json``)."""
    z = NpzArrays(path)
    try:
        if "facts_json" not in z:
            return {}
        return json.loads(str(z["facts_json"]))
    finally:
        z.close()


def packaged_data_dir() -> Path:
    """The folder of the packaged real data (prcl/data inside the installed package)."""
    try:
        p = Path(str(resources.files("prcl.data")))
        if p.is_dir():
            return p
    except Exception:  # pragma: no cover - fall back to the module path
        pass
    return Path(__file__).resolve().parent / "data"


def packaged_datasets() -> list:
    """Names (file stems) of the packaged similarity-matrix pairs, sorted."""
    return sorted(p.stem for p in packaged_data_dir().glob("*.npz"))


def packaged_path(name: str) -> Path:
    """The .npz of a packaged dataset by name (stem, with or without .npz)."""
    stem = name[:-4] if name.endswith(".npz") else name
    p = packaged_data_dir() / f"{stem}.npz"
    if not p.is_file():
        raise InputError(f"no packaged dataset {name!r}; available: {', '.join(packaged_datasets())}")
    return p


__all__ = ["READ_EXTENSIONS", "WRITE_EXTENSIONS", "load_array", "load_similarity", "open_bundle",
           "load_ground_truth", "is_sparse_layout", "SPARSE_KEYS",
           "check_readable", "check_output", "pick_array", "write_atomic", "save_matrix", "read_facts",
           "packaged_data_dir", "packaged_datasets", "packaged_path", "label", "NpzArrays", "MatArrays"]
