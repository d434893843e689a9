"""Writing results: the output path checked before any work, every file written to a temporary
file in its folder and renamed onto the path (a failed or interrupted write leaves nothing and
never touches an existing file), ``.npy`` / ``.npz`` with the run's facts, and those facts read
back."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from ..errors import InputError
from .read import WRITE_EXTENSIONS, NpzArrays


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
