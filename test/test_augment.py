"""Student augmentation: rotation about z (2-D) / a random axis (3-D), centring, exact T_aug."""

from __future__ import annotations

import numpy as np
import pytest

from direg_core.cloud import Scan
from direg_core.config import AugmentConfig
from direg_core.training.augment import augment_points, transformed_scan
from direg_core.transforms import is_rigid, yaw_of


def _cloud(dim: int, n: int = 200, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-20, 20, size=(n, 3)) + [50.0, -30.0, 2.0]
    if dim == 2:
        pts[:, 2] = 0.0
    return pts


@pytest.mark.parametrize("dim", [2, 3])
def test_transform_maps_original_onto_augmented_and_centres(dim: int) -> None:
    pts = _cloud(dim)
    aug, T = augment_points(pts, dim, AugmentConfig(), np.random.default_rng(1))
    assert is_rigid(T)
    np.testing.assert_allclose(pts @ T[:3, :3].T + T[:3, 3], aug, atol=1e-12)
    np.testing.assert_allclose(aug[:, :dim].mean(0), 0.0, atol=1e-9)
    if dim == 2:
        # Planar: rotation about z only, z untouched.
        np.testing.assert_allclose(T[2], [0, 0, 1, 0], atol=1e-12)
        np.testing.assert_allclose(aug[:, 2], 0.0)


def test_2d_angle_stays_within_the_bound_and_covers_it() -> None:
    cfg = AugmentConfig(max_rotation_deg=30.0)
    rng = np.random.default_rng(2)
    yaws = [np.degrees(yaw_of(augment_points(_cloud(2), 2, cfg, rng)[1])) for _ in range(300)]
    assert max(np.abs(yaws)) <= 30.0 + 1e-9
    assert min(yaws) < -25 and max(yaws) > 25


def test_3d_axes_vary_and_full_range_rotates_far() -> None:
    rng = np.random.default_rng(3)
    axes, angles = [], []
    for _ in range(200):
        R = augment_points(_cloud(3), 3, AugmentConfig(), rng)[1][:3, :3]
        w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        axes.append(w / (np.linalg.norm(w) + 1e-12))
        angles.append(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    axes = np.array(axes)
    assert np.abs(axes).mean(0).min() > 0.3  # not stuck on one axis
    assert max(angles) > 150


def test_no_rotation_no_centring_is_identity() -> None:
    pts = _cloud(3)
    aug, T = augment_points(
        pts, 3, AugmentConfig(max_rotation_deg=0.0, center=False), np.random.default_rng(0)
    )
    np.testing.assert_allclose(T, np.eye(4), atol=1e-12)
    np.testing.assert_array_equal(aug, pts)


def test_transformed_scan_rebuilds_the_augmented_points_exactly() -> None:
    pts = _cloud(2, 50)
    scan = Scan(
        points=pts, features=np.arange(50, dtype=np.float32)[:, None], feature_names=("rcs",)
    )
    aug, T = augment_points(pts, 2, AugmentConfig(), np.random.default_rng(4))
    moved = transformed_scan(scan, T)
    np.testing.assert_array_equal(moved.points, aug)
    np.testing.assert_array_equal(moved.features, scan.features)
