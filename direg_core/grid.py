"""Unique rows of integer arrays (voxel coordinates, index pairs) through packed int64 keys.

``np.unique(a, axis=0)`` sorts the rows as structured records, about five times slower than
sorting one int64 key per row; the keys here order the rows as it does (first column most
significant), so the results are the same, order included.
"""

from __future__ import annotations

import numpy as np


def row_keys(a: np.ndarray) -> np.ndarray | None:
    """One int64 per row of the (N, D) integer array ``a``, in the rows' lexicographic order;
    None where the rows' box has too many cells to pack."""
    if len(a) == 0:
        return np.zeros(0, np.int64)
    lo = a.min(0)
    ext = a.max(0).astype(np.int64) - lo + 1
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
