"""Synthetic correspondence sets with a known pose, for the solver tests."""

from __future__ import annotations

import numpy as np

from direg_core.transforms import from_rt, rotation_about_axis, se2


def random_pose(rng: np.random.Generator, dim: int) -> np.ndarray:
    if dim == 2:
        return se2(*rng.uniform(-10, 10, 2), rng.uniform(-np.pi, np.pi))
    return from_rt(
        rotation_about_axis(rng.normal(size=3), rng.uniform(0, np.pi)), rng.uniform(-1, 1, 3)
    )


def correspondences(rng, dim, K, outlier_fraction, extent, noise, T=None):
    """K putative matches, a fraction replaced by uniform outliers: (P, Q, T, inlier mask)."""
    T = random_pose(rng, dim) if T is None else T
    P = rng.uniform(-extent, extent, (K, dim))
    Q = P @ T[:dim, :dim].T + T[:dim, 3] + rng.normal(0, noise, (K, dim))
    out = rng.random(K) < outlier_fraction
    Q[out] = rng.uniform(-1.2 * extent, 1.2 * extent, (int(out.sum()), dim)) + T[:dim, 3]
    return P, Q, T, ~out
