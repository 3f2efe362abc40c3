"""SE(3) RANSAC over putative correspondences with open3d (3-point samples), as FCGF / DiReg do."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from direg_core.config import RansacConfig
from direg_core.solvers.refine import refine_staged
from direg_core.solvers.result import (
    SolverResult,
    check_pair,
    check_threshold,
    failed_result,
    is_degenerate,
)

_reg = o3d.pipelines.registration


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
    return pc


def ransac_3d(
    src: np.ndarray, tgt: np.ndarray, threshold: float, cfg: RansacConfig
) -> SolverResult:
    """Robust SE(3) pose from putative correspondences ``src[k] <-> tgt[k]`` ((K, 3) each).

    open3d ``registration_ransac_based_on_correspondence``: 3-point samples, inlier distance
    ``threshold`` (tau_1, metres), checkers EdgeLength(``cfg.edge_length_ratio``, 0.8 in FCGF) and
    Distance(tau_1), at most ``cfg.iterations`` draws with early stop at ``cfg.confidence``,
    point-to-point estimation without scale. open3d's RNG is seeded with ``cfg.seed`` first so a
    run is repeatable. The inlier mask is recomputed here over the correspondences
    (``||T p - q|| < tau_1``) because open3d's reported ``fitness`` counts any target point
    within tau_1, not the correspondence's own partner. With ``cfg.refine`` the pose is refit by
    least squares on those inliers (``refine_staged``). Too few correspondences or coincident
    points give ``ok=False`` with the identity.
    """
    P, Q = check_pair(src, tgt, 3, "src", "tgt")
    tau = check_threshold(threshold)
    K = len(P)
    if K < 3:
        return failed_result(K, f"ransac_3d needs at least 3 correspondences, got {K}")
    bad = is_degenerate(P, Q)
    if bad:
        return failed_result(K, bad)
    # Centre (one shared shift per cloud) so open3d's float math is not hurt by map-frame offsets.
    cp, cq = P.mean(0), Q.mean(0)
    idx = np.arange(K, dtype=np.int32)
    corres = o3d.utility.Vector2iVector(np.stack([idx, idx], axis=1))
    checkers = [
        _reg.CorrespondenceCheckerBasedOnEdgeLength(cfg.edge_length_ratio),
        _reg.CorrespondenceCheckerBasedOnDistance(tau),
    ]
    o3d.utility.random.seed(int(cfg.seed))
    res = _reg.registration_ransac_based_on_correspondence(
        _cloud(P - cp),
        _cloud(Q - cq),
        corres,
        tau,
        _reg.TransformationEstimationPointToPoint(False),
        3,
        checkers,
        _reg.RANSACConvergenceCriteria(int(cfg.iterations), float(cfg.confidence)),
    )
    Tc = np.asarray(res.transformation, dtype=np.float64)
    T = Tc.copy()
    T[:3, 3] = Tc[:3, 3] + cq - Tc[:3, :3] @ cp
    T, inl = refine_staged(P, Q, T, tau, cfg)
    n = int(inl.sum())
    if n < 3:
        return failed_result(
            K, f"ransac_3d found no pose with >= 3 inliers within {tau} m", int(cfg.iterations)
        )
    return SolverResult(
        T=T, inliers=inl, inlier_ratio=n / K, num_inliers=n, iterations=int(cfg.iterations)
    )
