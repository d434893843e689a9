"""The problem a command reads: INPUT (+ --db / --q) or --db-desc / --q-desc (``.npy``,
``.npz``, ``.mat``, ``.csv``, hloc's HDF5 with image names) as the options that name them, the
checks of their shapes and names before any work, the arrays loaded for the library call, and
the facts of the run written beside the result (``result_facts``). Shared by ``prcl optimize``
and ``prcl online``."""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

import prcl
from prcl import io
from prcl.errors import InputError
from prcl.hdf5 import GLOBAL_DESCRIPTOR, read_descriptors
from prcl.pairs import read_names

from .context import info, reported_warnings
from .options import input_path, key_opt, option_group

# ------------------------------------------------------------------------------ the problem
# INPUT (+ --db / --q) or --db-desc / --q-desc, and the ICM factors: the options and the
# loading shared by `optimize` and `online`.


def problem_opts(q_desc_help="Query descriptors (N x d) instead of INPUT; needs --db-desc."):
    """INPUT and the options naming S, S_db, S_q or the descriptors: the command gets
    ``problem``, a :class:`ProblemSpec` whose usage was checked (check_problem) before any
    work; ``problem.load()`` reads the arrays (after the device is resolved)."""
    return option_group("problem", [
        input_path("input", required=False),
        click.option("--db", "db", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
                     help="Intra-database similarities S_db (M x M). Default: S_db of an "
                          ".npz/.mat INPUT."),
        click.option("--q", "q", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
                     help="Intra-query similarities S_q (N x N). Default: S_q of an .npz/.mat INPUT."),
        key_opt,
        click.option("--db-key", metavar="NAME", default=None,
                     help="Array in an .npz/.mat --db or --db-desc (default: S_db, resp. D_db / X_db); "
                          "in an HDF5 --db-desc the dataset of each image (default: global_descriptor)."),
        click.option("--q-key", metavar="NAME", default=None,
                     help="Array in an .npz/.mat --q or --q-desc (default: S_q, resp. D_q / X_q)."),
        click.option("--no-db", is_flag=True, help="Ignore an S_db carried by INPUT (no database factors)."),
        click.option("--no-q", is_flag=True, help="Ignore an S_q carried by INPUT (no query factors)."),
        click.option("--db-desc", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
                     help="Database descriptors (M x d) instead of INPUT; needs --q-desc. An .h5 / "
                          ".hdf5 file is read in hloc's layout (see --db-prefix, --db-names)."),
        click.option("--q-desc", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
                     help=q_desc_help),
        click.option("--db-prefix", metavar="PREFIX", default=None,
                     help="HDF5 --db-desc (hloc's layout: one group per image, dataset "
                          "global_descriptor): the images whose name starts with PREFIX (e.g. db/), "
                          "sorted by name."),
        click.option("--q-prefix", metavar="PREFIX", default=None,
                     help="HDF5 --q-desc: the images whose name starts with PREFIX (e.g. query/)."),
        click.option("--db-names", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
                     help="List file of database image names, one a line: with an HDF5 --db-desc "
                          "the images and their order; otherwise the names of S's rows (for "
                          "--pairs / --matches)."),
        click.option("--q-names", metavar="FILE", type=click.Path(exists=True, dir_okay=False),
                     help="List file of query image names (as --db-names, for S's columns)."),
    ], ProblemSpec.checked)


#: Descriptor files read as HDF5 (prcl.hdf5, hloc's layout).
HDF5_EXTENSIONS = (".h5", ".hdf5")


def is_hdf5(path) -> bool:
    return path is not None and Path(path).suffix.lower() in HDF5_EXTENSIONS


class ProblemSpec:
    """What problem_opts named: INPUT (+ --db / --q / keys) or --db-desc / --q-desc (+ HDF5
    prefixes), and the image names (--db-names / --q-names)."""

    def __init__(self, input, db, q, key, db_key, q_key, no_db, no_q, db_desc, q_desc,
                 db_prefix=None, q_prefix=None, db_names=None, q_names=None):
        self.input, self.db, self.q, self.key, self.db_key, self.q_key = input, db, q, key, db_key, q_key
        self.no_db, self.no_q, self.db_desc, self.q_desc = no_db, no_q, db_desc, q_desc
        self.db_prefix, self.q_prefix, self.db_names, self.q_names = db_prefix, q_prefix, db_names, q_names

    @classmethod
    def checked(cls, **values) -> "ProblemSpec":
        spec = cls(**values)
        check_problem(spec.input, spec.db, spec.q, spec.key, spec.no_db, spec.no_q, spec.db_desc,
                      spec.q_desc)
        check_names_usage(spec.db_desc, spec.db_prefix, spec.db_names, "--db")
        check_names_usage(spec.q_desc, spec.q_prefix, spec.q_names, "--q")
        return spec

    @property
    def descriptors(self) -> bool:
        return self.db_desc is not None

    def load(self) -> "Problem":
        return load_problem(self.input, self.db, self.q, self.key, self.db_key, self.q_key,
                            self.no_db, self.no_q, self.db_desc, self.q_desc, self.db_prefix,
                            self.q_prefix, self.db_names, self.q_names)


def check_names_usage(desc, prefix, names, side):
    """--db-prefix needs an HDF5 --db-desc, and goes without --db-names (likewise --q-)."""
    if prefix is not None and not is_hdf5(desc):
        raise click.UsageError(f"{side}-prefix picks images of an HDF5 {side}-desc "
                               f"({', '.join(HDF5_EXTENSIONS)})")
    if prefix is not None and names is not None:
        raise click.UsageError(f"give either {side}-prefix or {side}-names, not both")


class Problem:
    """What load_problem read: ``inputs`` (S, S_db, S_q or X_db, X_q: the keyword arguments
    of the library call), ``files`` (array name -> label, for error messages), ``sources``
    (the facts' source_* entries), ``shape`` (M, N as far as known) and ``has_gt`` (the
    INPUT bundle carries GThard)."""

    def __init__(self, inputs, files, sources, shape, has_gt=False, names=(None, None)):
        self.inputs, self.files, self.sources, self.shape, self.has_gt = inputs, files, sources, shape, has_gt
        self.names = names              # (database names, query names): lists of str, or None

    @property
    def descriptors(self) -> bool:
        return "X_db" in self.inputs


def _side(path, key, name, hint, bundle, input_file, disabled):
    """S_db / S_q: the given file, else the array of that name in INPUT's bundle."""
    if path is not None:
        return io.load_array(path, key, (name,), hint)
    if key is not None:
        if disabled or bundle is None:
            raise click.UsageError(f"{hint} needs {hint[:-4]} FILE or an .npz/.mat INPUT that carries it")
        return io.pick_array(bundle, input_file, key, (name,), hint)
    if disabled or bundle is None or name not in bundle:
        return None, None
    return bundle[name], io.label(input_file, name)


def _rows(A) -> int | None:
    return int(np.shape(A)[0]) if np.ndim(A) == 2 else None


def check_problem(input, db, q, key, no_db, no_q, db_desc, q_desc):
    """Usage errors of problem_opts' combination, before any work (device, files)."""
    desc_mode = db_desc is not None or q_desc is not None
    if desc_mode:
        if db_desc is None or q_desc is None:
            raise click.UsageError("--db-desc and --q-desc go together: give both")
        if input is not None or db is not None or q is not None or key is not None:
            raise click.UsageError("give either INPUT (with --db/--q) or --db-desc/--q-desc, not both")
    elif input is None:
        raise click.UsageError("missing INPUT (or --db-desc and --q-desc)")
    if no_db and db is not None:
        raise click.UsageError("--db and --no-db contradict each other")
    if no_q and q is not None:
        raise click.UsageError("--q and --no-q contradict each other")


def _descriptors(path, key, prefix, names_file, default_keys, hint):
    """(X, label, names) of --db-desc / --q-desc: HDF5 in hloc's layout (prcl.hdf5; names
    from the file), else an array file (names from the list file, if any)."""
    if is_hdf5(path):
        with reported_warnings():
            X, names = read_descriptors(path, prefix or "", names_file, key or GLOBAL_DESCRIPTOR)
        return X, (f"{path}[{prefix}]" if prefix else str(path)), names
    X, lab = io.load_array(path, key, default_keys, hint)
    return X, lab, (read_names(names_file) if names_file is not None else None)


def _check_count(names, count, names_file, what):
    if names is not None and count is not None and len(names) != count:
        raise InputError(f"{names_file}: {len(names)} names for {count} {what}")
    return names


def load_problem(input, db, q, key, db_key, q_key, no_db, no_q, db_desc, q_desc, db_prefix=None,
                 q_prefix=None, db_names=None, q_names=None) -> Problem:
    """Read the arrays that problem_opts name (checked by check_problem; an .npz / .mat INPUT
    opened once) and the image names (HDF5 descriptors, or --db-names / --q-names)."""
    if db_desc is not None:
        X_db, lab_db, n_db = _descriptors(db_desc, db_key, db_prefix, db_names, ("D_db", "X_db"),
                                          "--db-key")
        X_q, lab_q, n_q = _descriptors(q_desc, q_key, q_prefix, q_names, ("D_q", "X_q"), "--q-key")
        shape = (_rows(X_db), _rows(X_q))
        names = (_check_count(n_db, shape[0], db_names, "database descriptors (rows of --db-desc)"),
                 _check_count(n_q, shape[1], q_names, "query descriptors (rows of --q-desc)"))
        return Problem(dict(X_db=X_db, X_q=X_q), {"X_db": lab_db, "X_q": lab_q, "S": f"{lab_db} x {lab_q}"},
                       {"db_desc": lab_db, "q_desc": lab_q}, shape, names=names)
    bundle = io.open_bundle(input)              # .npz / .mat: opened once, arrays read once
    if bundle is not None:
        S, lab_s = io.pick_array(bundle, input, key, ("S",), "--key")
    else:
        S, lab_s = io.load_array(input, key, ("S",), "--key")
    try:
        S_db, lab_db = _side(db, db_key, "S_db", "--db-key", bundle, input, no_db)
        S_q, lab_q = _side(q, q_key, "S_q", "--q-key", bundle, input, no_q)
        has_gt = bundle is not None and ("GThard" in bundle or "GT" in bundle)
    finally:
        if bundle is not None:
            bundle.close()                      # every array it holds has been read
    shape = tuple(int(x) for x in np.shape(S)) if np.ndim(S) == 2 else (None, None)
    info(f"S: {lab_s}" + (f", S_db: {lab_db}" if lab_db else ", no S_db")
         + (f", S_q: {lab_q}" if lab_q else ", no S_q"), level=1)
    names = (_check_count(read_names(db_names) if db_names else None, shape[0], db_names,
                          f"database images (rows of {lab_s})"),
             _check_count(read_names(q_names) if q_names else None, shape[1], q_names,
                          f"query images (columns of {lab_s})"))
    return Problem(dict(S=S, S_db=S_db, S_q=S_q), {"S": lab_s, "S_db": lab_db, "S_q": lab_q},
                   {"input": lab_s, "db": lab_db or "", "q": lab_q or ""}, shape, has_gt, names)


def result_facts(result, sources: dict) -> dict:
    """The facts written beside S in an .npz output."""
    facts = {
        "iterations": int(result.iterations),
        "converged": bool(result.converged),
        "w_seq": float(result.w_seq),
        "backoffs": int(result.backoffs),
        "delta": float(result.delta),
        "seconds": float(result.seconds),
        "device": str(result.device),
        "backend": str(result.backend),
        "prcl_version": prcl.__version__,
    }
    for k, v in (result.params or {}).items():
        facts[f"param_{k}"] = v
    choice = getattr(result, "choice", None)
    if choice is not None:                     # what the defaults chose, and why
        facts["choice"] = choice.line()
    for k, v in sources.items():
        facts[f"source_{k}"] = v
    return facts
