"""The covariance of a registration, from its inlier correspondences (Gauss-Newton at the fit).

register_node publishes it with every pose; ``direg align`` weighs the pose graph's edges by it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from direg_core.config import VoxelConfig
from direg_core.transforms import apply

# Variance (m^2, rad^2) put on the axes a planar (D = 2) estimate fixes by construction
# (z, roll, pitch): small, since the planar model really does hold them at zero.
PLANAR_FIXED_VARIANCE = 1e-6


def covariance_from_inliers(
    scan_points_in_ref: np.ndarray, ref_points: np.ndarray, dim: int, voxel_size: float
) -> np.ndarray:
    """6x6 covariance (x y z roll pitch yaw, in the reference frame) of a rigid fit on inliers.

    Gauss-Newton: ``sigma^2 (J^T J)^-1`` with J the Jacobian of the residuals
    ``T·s - r`` under a small motion of T applied in the reference frame. ``sigma^2`` is the
    residual variance, floored at the voxel quantisation noise ``voxel_size^2 / 12``: the points
    are one kept point per voxel. Too few or degenerate inliers give a large (1e6) variance.
    """
    q = np.asarray(scan_points_in_ref, float)[:, :dim]
    r = q - np.asarray(ref_points, float)[:, :dim]
    k = len(q)
    n_par = 3 if dim == 2 else 6
    cov = np.eye(6) * 1e6
    if dim == 2:
        cov[2, 2] = cov[3, 3] = cov[4, 4] = PLANAR_FIXED_VARIANCE
    if k * dim <= n_par:
        return cov
    sigma2 = max(float((r**2).sum()) / (k * dim - n_par), voxel_size**2 / 12.0)
    J: np.ndarray
    if dim == 2:
        J = np.zeros((k, 2, 3))
        J[:, 0, 0] = J[:, 1, 1] = 1.0
        J[:, 0, 2], J[:, 1, 2] = -q[:, 1], q[:, 0]
        idx = [0, 1, 5]
    else:
        J = np.zeros((k, 3, 6))
        J[:, :, :3] = np.eye(3)
        # d(R q)/d(omega) = -[q]_x
        J[:, 0, 4], J[:, 0, 5] = q[:, 2], -q[:, 1]
        J[:, 1, 3], J[:, 1, 5] = -q[:, 2], q[:, 0]
        J[:, 2, 3], J[:, 2, 4] = q[:, 1], -q[:, 0]
        idx = list(range(6))
    J = J.reshape(-1, n_par)
    info = J.T @ J
    if np.linalg.cond(info) > 1e12:
        return cov
    sub = sigma2 * np.linalg.inv(info)
    cov[np.ix_(idx, idx)] = sub
    return cov


def registration_covariance(reg: Any, voxel: VoxelConfig) -> np.ndarray:
    """6x6 covariance of ``reg.T_target_from_source`` (x y z roll pitch yaw, in the target
    frame) from a ``Registration``'s inlier correspondences."""
    corr = reg.correspondences[reg.inliers]
    moved = apply(reg.T_correction, reg.source_voxels.points[corr[:, 0]])
    return covariance_from_inliers(
        moved, reg.target_voxels.points[corr[:, 1]], voxel.dim, voxel.voxel_size
    )
