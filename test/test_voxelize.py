"""Voxelisation: one kept point per voxel (the first in input order), in np.unique's row order;
unique rows through packed keys (direg_core.grid)."""

from __future__ import annotations

import numpy as np
import pytest

from direg_core.errors import DiregInputError
from direg_core.grid import column_bounds, unique_rows
from direg_core.voxelize import voxelize_points


def _reference(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    coords = np.floor(points / voxel).astype(np.int64)
    _, kept, inverse = np.unique(coords, axis=0, return_index=True, return_inverse=True)
    return coords[kept], kept, inverse.reshape(-1)


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("spread", [40.0, 1e17])  # a box too large to pack: the rows themselves
def test_voxels_are_np_uniques_rows_with_the_first_point_of_each(dim: int, spread: float) -> None:
    rng = np.random.default_rng(dim)
    pts = rng.uniform(-spread, spread, (3000, dim))
    pts[1500:] = pts[rng.integers(0, 1500, 1500)] + rng.uniform(-0.2, 0.2, (1500, dim))
    feats = rng.normal(size=(3000, 2)).astype(np.float32)
    vox = voxelize_points(pts, feats, 0.5)
    coords, kept, inverse = _reference(pts, 0.5)
    np.testing.assert_array_equal(vox.coords, coords)
    np.testing.assert_array_equal(vox.kept, kept)
    np.testing.assert_array_equal(vox.point_to_voxel, inverse)
    np.testing.assert_array_equal(vox.points, pts[kept])
    np.testing.assert_array_equal(vox.features, feats[kept])
    assert np.all(kept == np.array([np.flatnonzero(inverse == v)[0] for v in range(len(kept))]))


def test_bad_points_are_named() -> None:
    with pytest.raises(DiregInputError, match="NaN or inf"):
        voxelize_points(np.array([[0.0, np.nan]]), np.ones((1, 1), np.float32), 0.5)
    with pytest.raises(DiregInputError, match="empty"):
        voxelize_points(np.zeros((0, 2)), np.ones((0, 1), np.float32), 0.5)


def test_unique_rows_is_np_uniques_whatever_the_rows() -> None:
    """``grid.unique_rows`` (behind voxelisation, the 2-D density check and the rival negatives)
    gives ``np.unique(axis=0)``'s rows, first indices and inverse, for empty input too."""
    rng = np.random.default_rng(3)
    for a in (
        rng.integers(-5, 5, (500, 2)),
        rng.integers(0, 3, (200, 4)),
        np.zeros((0, 2), np.int64),
        np.array([[2**61, -(2**61)], [0, 0], [2**61, -(2**61)]]),  # too large to pack
    ):
        rows, first, inverse = unique_rows(a)
        r, f, i = np.unique(a, axis=0, return_index=True, return_inverse=True)
        np.testing.assert_array_equal(rows, r.reshape(-1, a.shape[1]))
        np.testing.assert_array_equal(first, f)
        np.testing.assert_array_equal(inverse, i.reshape(-1))


def test_column_bounds_are_the_axis_0_min_and_max() -> None:
    rng = np.random.default_rng(4)
    for a in (rng.normal(size=(1740, 2)), rng.integers(-9, 9, (50, 3)), np.ones((1, 4))):
        lo, hi = column_bounds(a)
        np.testing.assert_array_equal(lo, a.min(0))
        np.testing.assert_array_equal(hi, a.max(0))
