"""Student augmentation: a random rotation plus centring, returned as ``T_aug_from_orig``.

The rotation is about z in 2-D (planar radar) and about a uniformly random axis in 3-D, with the
angle uniform in ``[-max_rotation_deg, max_rotation_deg]`` (360 gives a uniform heading, as FCGF's
``rotation_range``). Centring subtracts the centroid of the rotated cloud (x, y only in 2-D so a
planar scan stays at z = 0). The 4x4 is kept so that pseudo-poses found in the original frames can
be mapped into the augmented ones (and back, for the ``teacher_aug`` mode).
"""

from __future__ import annotations

import numpy as np

from direg_core.cloud import Scan
from direg_core.config import AugmentConfig
from direg_core.transforms import rotation_about_axis


def random_rotation(dim: int, max_rotation_deg: float, rng: np.random.Generator) -> np.ndarray:
    """3x3 rotation: about z in 2-D, about a random unit axis in 3-D."""
    angle = np.radians(max_rotation_deg) * rng.uniform(-1.0, 1.0)
    if dim == 2:
        axis = np.array([0.0, 0.0, 1.0])
    else:
        axis = rng.normal(size=3)
        # A normal draw normalised is uniform on the sphere; the guard only avoids a zero vector.
        axis = axis / max(float(np.linalg.norm(axis)), 1e-12)
    return rotation_about_axis(axis, angle)


def augmentation_transform(
    points: np.ndarray, dim: int, cfg: AugmentConfig, rng: np.random.Generator
) -> np.ndarray:
    """Draw ``T_aug_from_orig`` (4x4) for an (N, 3) cloud: rotate, then centre the rotated cloud."""
    T = np.eye(4)
    T[:3, :3] = random_rotation(dim, cfg.max_rotation_deg, rng)
    if cfg.center and len(points):
        rotated_mean = points.mean(axis=0) @ T[:3, :3].T
        T[:dim, 3] = -rotated_mean[:dim]
    return T


def augment_points(
    points: np.ndarray, dim: int, cfg: AugmentConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Augmented (N, 3) points and the ``T_aug_from_orig`` that produced them."""
    T = augmentation_transform(points, dim, cfg, rng)
    return points @ T[:3, :3].T + T[:3, 3], T


def transformed_scan(scan: Scan, T: np.ndarray) -> Scan:
    """A copy of ``scan`` moved by the 4x4 ``T`` (the arithmetic of :func:`augment_points`, so a
    scan rebuilt from a stored ``T_aug_from_orig`` has exactly the augmented points: the
    ``teacher_aug`` teacher registers these copies)."""
    return Scan(
        points=scan.points @ T[:3, :3].T + T[:3, 3],
        features=scan.features,
        feature_names=scan.feature_names,
        stamp_ns=scan.stamp_ns,
        frame_id=scan.frame_id,
        drive=scan.drive,
        index=scan.index,
    )
