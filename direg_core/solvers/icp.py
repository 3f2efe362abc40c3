"""Point-to-point ICP refinement: open3d in 3-D, a small cKDTree implementation in 2-D."""

from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from direg_core.config import IcpConfig
from direg_core.errors import DiregInputError
from direg_core.solvers.result import as_points, check_threshold
from direg_core.solvers.rigid_fit import rigid_fit

_reg = o3d.pipelines.registration
# 2-D convergence: stop when one update moves less than this (rad / m).
_EPS_ANGLE = 1e-7
_EPS_TRANS = 1e-6


def _check_T(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise DiregInputError(f"{name} must be a finite 4x4 matrix, got shape {T.shape}")
    return T


def icp(
    src_pts: np.ndarray, tgt_pts: np.ndarray, T_init: np.ndarray, cfg: IcpConfig, dim: int
) -> np.ndarray:
    """Refine ``T_init`` (4x4 ``T_target_from_source``) by point-to-point ICP.

    ``src_pts`` (N, dim), ``tgt_pts`` (M, dim) (dim = 2 also accepts (N, 3), z ignored). Pairs are
    nearest neighbours within ``cfg.max_correspondence_distance`` (3DMatch: 0.07 m, FCGF's value),
    at most ``cfg.iterations`` rounds. 3-D uses open3d ``registration_icp``; 2-D is done here and
    only updates the planar part: the result is ``dT_se2 @ T_init``, so the z row of ``T_init``
    is untouched. With fewer than 3 pairs in range the current estimate is returned unchanged.
    """
    P = as_points(src_pts, "src_pts", dim, allow_extra_z=True)
    Q = as_points(tgt_pts, "tgt_pts", dim, allow_extra_z=True)
    T = _check_T(T_init, "T_init").copy()
    dmax = check_threshold(cfg.max_correspondence_distance, "icp.max_correspondence_distance")
    if len(P) < 3 or len(Q) < 3 or cfg.iterations < 1:
        return T
    if dim == 3:
        s, t = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
        s.points = o3d.utility.Vector3dVector(P)
        t.points = o3d.utility.Vector3dVector(Q)
        res = _reg.registration_icp(
            s,
            t,
            dmax,
            T,
            _reg.TransformationEstimationPointToPoint(False),
            _reg.ICPConvergenceCriteria(max_iteration=int(cfg.iterations)),
        )
        return np.asarray(res.transformation, dtype=np.float64).copy()
    tree = cKDTree(Q)
    for _ in range(int(cfg.iterations)):
        moved = P @ T[:2, :2].T + T[:2, 3]
        d, j = tree.query(moved, distance_upper_bound=dmax)
        m = np.isfinite(d)
        if m.sum() < 3:
            break
        dT = rigid_fit(moved[m], Q[j[m]])  # SE(2) embedded: rows 2-3 are identity
        T = dT @ T
        if abs(np.arctan2(dT[1, 0], dT[0, 0])) < _EPS_ANGLE and np.hypot(*dT[:2, 3]) < _EPS_TRANS:
            break
    return T
