"""The files that let a run survive an interruption: one format for the online state
(prcl.Online.save / load, the map preparation of prcl.Online.prepare) and the batch checkpoints
(prcl.optimize(checkpoint=...)). A file is a zip archive (stored, not compressed) of .npy
arrays and one ``meta.json``: the kind of file, its format version, the JSON metadata and the
CRC-32 of every array's bytes (zip's own, checked again as each array is read back); writes are atomic (a temporary file in the same folder, fsync,
rename, fsync of the folder: prcl.io.write_atomic), so a kill at any instant leaves the old file or the new one.
Reading checks all of it and turns every problem (missing, truncated, flipped bytes, a foreign
file, another kind) into one InputError naming the file. Live objects are never pickled: a
small tree codec (:func:`encode` / :func:`decode`) stores plain values, numpy arrays (by
name, into the archive), array.array and the few registered classes by their attributes.
:func:`fingerprint` names an array by its shape, dtype and a CRC of a sample of its values."""
from __future__ import annotations

import io
import json
import mmap as mmap_
import os
import time
import zipfile
import zlib
from array import array

import numpy as np

from .errors import InputError
from .io import write_atomic

#: The format version written; files of other versions are refused.
VERSION = 1
META = "meta.json"
#: Bytes per write of an array (CRC-32 and copy while they are in cache).
CHUNK = 1 << 22
#: Arrays of at least this many bytes are memory-mapped by load(..., mmap=True).
MAP_MIN = 1 << 20
#: Rows (and columns) of the sample a fingerprint hashes.
SAMPLE = 257
#: Classes whose objects the codec stores by their attributes (registered by their modules).
CLASSES: dict = {}


def register(cls):
    """Let :func:`encode` store objects of ``cls`` by their __dict__ (a class decorator). A class
    with a ``restore_state(state)`` method is given the stored dict instead (to read the layout
    an older prcl wrote)."""
    CLASSES[f"{cls.__module__}.{cls.__qualname__}"] = cls
    return cls


# ---------------------------------------------------------------------------- the tree codec
def encode(value, arrays: dict, name: str = "v"):
    """A JSON-able tree for ``value``; its numpy arrays go into ``arrays`` under names that
    start with ``name``."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, float)) and not isinstance(value, (np.generic,)):
        return value if not isinstance(value, float) or np.isfinite(value) else {"__f__": repr(value)}
    if isinstance(value, (np.ndarray, np.generic)):
        arrays[name] = np.asarray(value)
        return {"__a__": name, "scalar": isinstance(value, np.generic)}
    if isinstance(value, array):
        arrays[name] = np.frombuffer(value.tobytes(), dtype=np.dtype(value.typecode))
        return {"__aa__": name, "typecode": value.typecode}
    if isinstance(value, list):
        return [encode(v, arrays, f"{name}.{i}") for i, v in enumerate(value)]
    if isinstance(value, tuple):
        return {"__t__": [encode(v, arrays, f"{name}.{i}") for i, v in enumerate(value)]}
    if isinstance(value, dict):
        if not all(isinstance(k, str) for k in value):
            raise TypeError(f"{name}: only dicts with str keys can be stored")
        return {"__d__": {k: encode(v, arrays, f"{name}.{k}") for k, v in value.items()}}
    key = f"{type(value).__module__}.{type(value).__qualname__}"
    if key in CLASSES:
        return {"__o__": key, "d": encode(dict(vars(value)), arrays, name)}
    raise TypeError(f"{name}: a {key} cannot be stored")


def decode(tree, arrays: dict):
    """The value :func:`encode` stored (arrays: the archive's)."""
    if isinstance(tree, list):
        return [decode(v, arrays) for v in tree]
    if not isinstance(tree, dict):
        return tree
    if "__f__" in tree:
        return float(tree["__f__"])
    if "__a__" in tree:
        a = arrays[tree["__a__"]]
        return a[()] if tree["scalar"] else a
    if "__aa__" in tree:
        return array(tree["typecode"], arrays[tree["__aa__"]].tobytes())
    if "__t__" in tree:
        return tuple(decode(v, arrays) for v in tree["__t__"])
    if "__d__" in tree:
        return {k: decode(v, arrays) for k, v in tree["__d__"].items()}
    if "__o__" in tree:
        obj = object.__new__(CLASSES[tree["__o__"]])
        state = decode(tree["d"], arrays)
        restore = getattr(obj, "restore_state", None)     # a class may read older layouts
        obj.__dict__.update(state) if restore is None else restore(state)
        return obj
    raise ValueError(f"unknown node {sorted(tree)}")


# ---------------------------------------------------------------------------- fingerprints
def _contiguous(a) -> np.ndarray:
    a = np.asarray(a)                       # np.ascontiguousarray would make a 0-d array 1-d
    return a if a.flags.c_contiguous else a.copy(order="C")


def _crc(a: np.ndarray) -> str:
    a = _contiguous(a).reshape(-1)
    return f"{zlib.crc32(a.view(np.uint8)) & 0xFFFFFFFF:08x}"


def fingerprint(a) -> dict:
    """Shape, dtype and a CRC-32 of a sample of the values of an array (up to SAMPLE evenly
    spaced rows, and as many columns: cheap for a 10^6 x 10^6 memory map)."""
    if a is None:
        return None
    a = np.asarray(a)
    out = {"shape": list(a.shape), "dtype": str(a.dtype)}
    if a.size:
        idx = [np.unique(np.linspace(0, n - 1, min(n, SAMPLE)).astype(np.int64)) for n in a.shape[:2]]
        out["sample"] = _crc(a[np.ix_(*idx)] if a.ndim == 2 else a[idx[0]])
    return out


def file_facts(paths) -> dict:
    """{path: {"bytes": size, "modified": UTC time to the nanosecond}} of the given files
    (those that exist)."""
    out = {}
    for p in paths or ():
        try:
            st = os.stat(p)
        except OSError:
            continue
        sec, ns = divmod(st.st_mtime_ns, 10 ** 9)
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(sec)) + f".{ns:09d}"
        out[str(p)] = {"bytes": st.st_size, "modified": when}
    return out


def differences(saved: dict, now: dict, prefix: str = "") -> list:
    """The keys (dotted) whose values differ between two metadata dicts, with both values."""
    out = []
    for k in sorted(set(saved) | set(now)):
        a, b = saved.get(k), now.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k} {a!r} (saved) vs {b!r} (now)")
    return out


# ---------------------------------------------------------------------------- files
def save(path, kind: str, meta: dict, arrays: dict):
    """Write ``meta`` (JSON-able) and ``arrays`` (name -> numpy array) to ``path`` atomically."""
    crcs = {}

    def write(f):
        with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
            for name, a in arrays.items():
                a = _contiguous(a)
                with z.open(name + ".npy", "w", force_zip64=True) as out:
                    np.lib.format.write_array_header_1_0(
                        out, np.lib.format.header_data_from_array_1_0(a))
                    # in chunks, from the array's own memory (a mapped device buffer too): zip
                    # takes the CRC-32 of each chunk while it is in cache, no copy of the array
                    data = memoryview(a.reshape(-1).view(np.uint8)) if a.size else b""
                    for i in range(0, len(data), CHUNK):
                        out.write(data[i:i + CHUNK])
                crcs[name] = f"{z.getinfo(name + '.npy').CRC:08x}"
            head = {"prcl": kind, "version": VERSION, "crc": crcs, "meta": meta}
            z.writestr(META, json.dumps(head))

    path = write_atomic(path, write)
    try:                                    # the rename itself survives a power cut
        dfd = os.open(os.path.dirname(os.path.abspath(path)), os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def _why(e: BaseException) -> str:
    return " ".join(str(e).split())[:120] or type(e).__name__


def _mapped(mm, info, crc: str, bad):
    """The array of a stored (uncompressed) member as a read-only view of the file's memory
    map ``mm``, after checking the CRC-32 of the member's bytes; None where it is not one
    :func:`save` wrote (zipfile then reads it and names the problem)."""
    if info.compress_type != zipfile.ZIP_STORED or info.flag_bits & 1:
        return None
    at = info.header_offset
    head = mm[at:at + 30]
    if len(head) < 30 or head[:4] != b"PK\x03\x04":
        return None
    start = at + 30 + int.from_bytes(head[26:28], "little") + int.from_bytes(head[28:30], "little")
    end = start + info.file_size
    if end > len(mm):
        raise bad(f"truncated: array {info.filename[:-4]} is cut off")
    member = memoryview(mm)[start:end]
    if f"{zlib.crc32(member) & 0xFFFFFFFF:08x}" != crc:
        raise bad(f"corrupted: the checksum of array {info.filename[:-4]} does not match")
    try:
        f = io.BytesIO(member[:min(len(member), 1 << 16)])
        version = np.lib.format.read_magic(f)
        read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                else np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = read(f)
    except Exception:
        return None
    if dtype.hasobject or fortran:
        return None
    count = int(np.prod(shape, dtype=np.int64))
    if f.tell() + count * dtype.itemsize != len(member):
        return None
    return np.frombuffer(mm, dtype=dtype, count=count, offset=start + f.tell()).reshape(shape)


def load(path, kind: str, what: str = "file", arrays: bool = True, mmap: bool = False):
    """(meta, arrays) of a file :func:`save` wrote with this ``kind``; InputError naming the
    file and the problem otherwise (``what``: how the message names the file). With
    ``arrays=False`` only the metadata is read (and checked): arrays is then {}. With
    ``mmap`` the arrays of MAP_MIN bytes or more are read-only views of a memory map of the
    file (checked by their CRC-32 like the rest; no copy is made: a map's 100 MB of
    descriptors are then uploaded straight from the page cache)."""
    want = arrays
    path = os.fspath(path)

    def bad(problem):
        return InputError(f"{what} {path}: {problem}")

    if not os.path.exists(path):
        raise bad("no such file")
    try:
        z = zipfile.ZipFile(path, "r")
    except Exception as e:                  # zipfile's errors of a damaged or foreign file vary
        raise bad(f"not a prcl {kind} file, or truncated ({_why(e)})") from None
    with z:
        try:
            head = json.loads(z.read(META))
        except KeyError:
            raise bad(f"not a prcl {kind} file (no {META})") from None
        except Exception as e:
            raise bad(f"corrupted or truncated metadata ({_why(e)})") from None
        if not isinstance(head, dict) or "prcl" not in head:
            raise bad(f"not a prcl {kind} file")
        if head["prcl"] != kind:
            raise bad(f"a prcl {head['prcl']} file, not a {kind} file")
        if head.get("version") != VERSION:
            raise bad(f"format version {head.get('version')}, this prcl reads version {VERSION}")
        arrays = {}
        mm = None
        if mmap and want and any(z.getinfo(n + ".npy").file_size >= MAP_MIN
                                 for n in head.get("crc", {}) if n + ".npy" in z.NameToInfo):
            with open(path, "rb") as f:
                mm = mmap_.mmap(f.fileno(), 0, access=mmap_.ACCESS_READ)
        for name, crc in (head.get("crc", {}) if want else {}).items():
            try:
                info = z.getinfo(name + ".npy")
            except KeyError:
                raise bad(f"truncated: array {name} is missing") from None
            if f"{info.CRC:08x}" != crc:
                raise bad(f"corrupted: the checksum of array {name} does not match")
            if mm is not None and info.file_size >= MAP_MIN:
                a = _mapped(mm, info, crc, bad)
                if a is not None:
                    arrays[name] = a
                    continue
            try:
                with z.open(info) as f:
                    a = np.lib.format.read_array(f, allow_pickle=False)
                    if f.read(1):           # to the end: zipfile checks the CRC-32 there
                        raise ValueError("data after the array")
            except Exception as e:          # numpy's header parser, zipfile: many kinds
                what_ = "checksum" if "CRC" in str(e) else "array"
                raise bad(f"corrupted or truncated {what_} of array {name} ({_why(e)})") from None
            arrays[name] = a
    return head["meta"], arrays


__all__ = ["save", "load", "encode", "decode", "fingerprint", "file_facts", "differences",
           "register"]
