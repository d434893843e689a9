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

The package's modules, one job each: :mod:`.read` (dense arrays), :mod:`.sparse` (sparse
matrices and ground truth), :mod:`.write` (checked, atomic outputs and their facts),
:mod:`.packaged` (the packaged data). Every name is re-exported here (``prcl.io.load_array``).
"""
from __future__ import annotations

from .read import (READ_EXTENSIONS, WRITE_EXTENSIONS, MatArrays, NpzArrays, check_readable,
                   label, load_array, open_bundle, pick_array)
from .sparse import SPARSE_KEYS, is_sparse_layout, load_ground_truth, load_similarity
from .write import check_output, read_facts, save_matrix, write_atomic
from .packaged import packaged_data_dir, packaged_datasets, packaged_path

__all__ = ["READ_EXTENSIONS", "WRITE_EXTENSIONS", "load_array", "load_similarity", "open_bundle",
           "load_ground_truth", "is_sparse_layout", "SPARSE_KEYS",
           "check_readable", "check_output", "pick_array", "write_atomic", "save_matrix", "read_facts",
           "packaged_data_dir", "packaged_datasets", "packaged_path", "label", "NpzArrays", "MatArrays"]
