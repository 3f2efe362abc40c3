"""Row arrays (points, voxel coordinates, index pairs): per-column bounds, and unique rows through
packed int64 keys.

numpy is slow on the two things these do. Reducing an (N, 2) or (N, 3) array along axis 0 walks
it with a stride: 65 µs for ``min(0)`` of 1,740 rows, against 9 µs for both bounds of a transposed
copy. ``np.unique(a, axis=0)`` sorts the rows as structured records: 825 µs on 1,000 voxel rows,
against 138 µs for one packed key per row. The keys order the rows as it does (first column most
significant), so the results are the same, order included.
"""

from __future__ import annotations

import numpy as np


def column_bounds(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) of each column of a non-empty (N, D) array: ``a.min(0), a.max(0)``, faster."""
    t = np.ascontiguousarray(a.T)
    return t.min(1), t.max(1)


def row_keys(a: np.ndarray) -> np.ndarray | None:
    """One int64 per row of the (N, D) integer array ``a``, in the rows' lexicographic order;
    None where the rows' box has too many cells to pack."""
    if len(a) == 0:
        return np.zeros(0, np.int64)
    lo, hi = column_bounds(a)
    ext = hi.astype(np.int64) - lo + 1
    if float(np.prod(ext.astype(np.float64))) >= 2.0**62:
        return None
    mult = np.cumprod(np.r_[ext[1:], 1][::-1])[::-1]
    return (a - lo) @ mult


def unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``np.unique(a, axis=0, return_index=True, return_inverse=True)`` of an (N, D) integer
    array: the unique rows (sorted), the index of each one's first occurrence, and the unique
    row of every input row."""
    keys = row_keys(a)
    if keys is None:
        rows, first, inverse = np.unique(a, axis=0, return_index=True, return_inverse=True)
        return rows, first, inverse.reshape(-1)
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    return a.take(first, 0), first, inverse.reshape(-1)
