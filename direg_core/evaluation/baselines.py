"""Non-learned "methods" scored beside the network: FPFH + RANSAC, and the coarse prior alone.

FPFH goes through exactly the same matching (``feature_correspondences``) and RANSAC (``solve``)
as the learned features, so the comparison isolates the descriptor.
"""

from __future__ import annotations

import time
from typing import Literal, overload

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from direg_core.config import IcpConfig, RansacConfig, without_prior
from direg_core.errors import DiregInputError
from direg_core.matching import feature_correspondences, nearest_only
from direg_core.solvers import solve
from direg_core.solvers.icp import icp
from direg_core.solvers.result import (
    SolverResult,
    as_points,
    check_threshold,
    failed_result,
    residual_inliers,
)
from direg_core.voxelize import voxelize_points

# Radii in voxels. 3-D: 2 (normals) and 5 (FPFH) as in the open3d global-registration tutorial
# and FCGF's FPFH baseline. 2-D radar returns are sparse (a few hundred per scan), so normals use
# a slightly wider 3-voxel disc to find enough neighbours for a stable line fit.
NORMAL_RADIUS_VOXELS = {2: 3.0, 3: 2.0}
FPFH_RADIUS_VOXELS = 5.0
NORMAL_MAX_NN = 30
FPFH_MAX_NN = 100


def _planar_normals(xy: np.ndarray, radius: float, viewpoint: np.ndarray | None) -> np.ndarray:
    """(N, 3) unit normals lying in the z = 0 plane, from 2-D PCA of each point's neighbours.

    The normal is the minor principal axis of the neighbours' 2x2 covariance (perpendicular to
    the local line, e.g. a guardrail). Points with fewer than 2 neighbours get the direction
    towards the viewpoint (or +x). Signs are flipped to face ``viewpoint`` when given.
    """
    N = len(xy)
    k = min(NORMAL_MAX_NN, N)
    d, j = cKDTree(xy).query(xy, k=k, distance_upper_bound=radius)
    d, j = d.reshape(N, k), j.reshape(N, k)
    m = np.isfinite(d)
    jj = np.where(m, j, 0)
    nb = xy[jj]  # (N, k, 2); masked rows are ignored through the weights
    w = m.astype(np.float64)
    cnt = w.sum(1)
    mu = (nb * w[..., None]).sum(1) / np.maximum(cnt, 1)[:, None]
    r = (nb - mu[:, None, :]) * w[..., None]
    a, b, c = (r[..., 0] ** 2).sum(1), (r[..., 0] * r[..., 1]).sum(1), (r[..., 1] ** 2).sum(1)
    theta = 0.5 * np.arctan2(2 * b, a - c)  # major axis angle of [[a, b], [b, c]]
    n2 = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
    to_view = (np.zeros(2) if viewpoint is None else viewpoint[:2]) - xy
    norm = np.linalg.norm(to_view, axis=1, keepdims=True)
    fallback = np.where(norm > 0, to_view / np.maximum(norm, 1e-12), [1.0, 0.0])
    isolated = (cnt < 2) | ((a + c) <= 1e-18)
    n2[isolated] = fallback[isolated]
    if viewpoint is not None:
        n2 *= np.where((n2 * to_view).sum(1) < 0, -1.0, 1.0)[:, None]
    return np.hstack([n2, np.zeros((N, 1))])


def fpfh_features(
    points: np.ndarray,
    voxel_size: float,
    dim: int,
    viewpoint: np.ndarray | tuple[float, ...] | None = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """(N, 33) float32 FPFH descriptors of (N, dim) points (normally voxel-downsampled ones).

    3-D: open3d normals (radius 2 voxels, 30 neighbours) and FPFH (radius 5 voxels, 100
    neighbours). 2-D: the points are embedded at z = 0 and given normals *in the plane* from
    2-D PCA (radius 3 voxels). Why: FPFH's angles are built from the normals and the offset
    between points; with normals along z every angle is 0 and the descriptor is constant, with
    in-plane normals two of its three angle histograms (phi: normal vs offset, theta: relative
    normal angle) carry the local 2-D shape and the third (alpha) is constant, which is still a
    usable rotation-invariant 2-D descriptor. FPFH is not invariant to normal sign flips, so normals
    are oriented towards ``viewpoint`` (default the frame origin, i.e. the sensor for clouds in
    their sensor frame; ``None`` leaves open3d's / PCA's arbitrary signs).
    """
    P = as_points(points, "points", dim, allow_extra_z=True)
    vs = check_threshold(voxel_size, "voxel_size")
    if len(P) == 0:
        raise DiregInputError("points is empty: no FPFH features to compute")
    vp = None if viewpoint is None else np.asarray(viewpoint, dtype=np.float64).reshape(-1)
    if vp is not None:
        if vp.shape not in ((2,), (3,)) or not np.all(np.isfinite(vp)):
            raise DiregInputError(f"viewpoint must be 2 or 3 finite numbers, got {viewpoint!r}")
        vp = np.concatenate([vp[:2], [0.0]]) if dim == 2 else vp
    pcd = o3d.geometry.PointCloud()
    if dim == 2:
        pcd.points = o3d.utility.Vector3dVector(np.hstack([P, np.zeros((len(P), 1))]))
        pcd.normals = o3d.utility.Vector3dVector(
            _planar_normals(P, NORMAL_RADIUS_VOXELS[2] * vs, vp)
        )
    else:
        pcd.points = o3d.utility.Vector3dVector(P)
        pcd.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(
                radius=NORMAL_RADIUS_VOXELS[3] * vs, max_nn=NORMAL_MAX_NN
            )
        )
        if vp is not None:
            pcd.orient_normals_towards_camera_location(vp)
    # open3d's stub drops the default of ``indices`` (None: every point), which the binding has.
    f = o3d.pipelines.registration.compute_fpfh_feature(  # type: ignore[call-arg]
        pcd,
        o3d.geometry.KDTreeSearchParamHybrid(radius=FPFH_RADIUS_VOXELS * vs, max_nn=FPFH_MAX_NN),
    )
    return np.ascontiguousarray(np.asarray(f.data).T, dtype=np.float32)


@overload
def fpfh_register(
    source_pts: np.ndarray,
    target_pts: np.ndarray,
    dim: int,
    voxel_size: float,
    ransac_cfg: RansacConfig,
    icp_cfg: IcpConfig,
    T_prior: np.ndarray | None = ...,
    return_correspondences: Literal[False] = ...,
    top_k: int = ...,
    timings: dict[str, float] | None = ...,
) -> SolverResult: ...


@overload
def fpfh_register(
    source_pts: np.ndarray,
    target_pts: np.ndarray,
    dim: int,
    voxel_size: float,
    ransac_cfg: RansacConfig,
    icp_cfg: IcpConfig,
    T_prior: np.ndarray | None = ...,
    *,
    return_correspondences: Literal[True],
    top_k: int = ...,
    timings: dict[str, float] | None = ...,
) -> tuple[SolverResult, np.ndarray, np.ndarray]: ...


@overload
def fpfh_register(
    source_pts: np.ndarray,
    target_pts: np.ndarray,
    dim: int,
    voxel_size: float,
    ransac_cfg: RansacConfig,
    icp_cfg: IcpConfig,
    T_prior: np.ndarray | None = ...,
    return_correspondences: bool = ...,
    top_k: int = ...,
    timings: dict[str, float] | None = ...,
) -> SolverResult | tuple[SolverResult, np.ndarray, np.ndarray]: ...


def fpfh_register(
    source_pts: np.ndarray,
    target_pts: np.ndarray,
    dim: int,
    voxel_size: float,
    ransac_cfg: RansacConfig,
    icp_cfg: IcpConfig,
    T_prior: np.ndarray | None = None,
    return_correspondences: bool = False,
    top_k: int = 1,
    timings: dict[str, float] | None = None,
) -> SolverResult | tuple[SolverResult, np.ndarray, np.ndarray]:
    """Classical baseline: FPFH -> feature NN (source -> target) -> RANSAC (+ ICP if enabled).

    RANSAC sees the ``top_k`` nearest FPFH features of each source voxel (``matching.top_k``,
    as the learned methods); the returned correspondences are the nearest ones.

    ``source_pts`` (N, dim) in the source frame, ``target_pts`` (M, dim) in the target frame
    (dim = 2 accepts (N, 3) with z ignored). With ``T_prior`` (guess of T_target_from_source) the
    source is first moved by it, as the Registrar does. Both clouds are voxelised at
    ``voxel_size`` (a no-op for already voxelised points). RANSAC uses
    ``tau_1 = ransac_cfg.inlier_threshold_voxels * voxel_size``. Returns a ``SolverResult`` whose
    ``T`` is the full ``T_target_from_source`` (correction @ prior) and whose inliers are over the
    correspondences under it; with ``return_correspondences`` also the (K, dim) correspondence
    points, the source ones in the prior frame (the frame the solver saw). ``timings``, when
    given, receives seconds per stage as the ``Registrar``'s: ``network`` (prior applied, both
    clouds voxelised, FPFH: the descriptor), ``matching`` and ``solver`` (RANSAC, ICP, inliers).
    """
    t0 = time.perf_counter()
    S = as_points(source_pts, "source_pts", dim, allow_extra_z=True)
    Tt = as_points(target_pts, "target_pts", dim, allow_extra_z=True)
    vs = check_threshold(voxel_size, "voxel_size")
    Tp = np.eye(4) if T_prior is None else np.asarray(T_prior, dtype=np.float64)
    if Tp.shape != (4, 4) or not np.all(np.isfinite(Tp)):
        raise DiregInputError(f"T_prior must be a finite 4x4 matrix, got shape {Tp.shape}")
    empty = np.zeros((0, dim))

    def out(res: SolverResult, sc: np.ndarray = empty, tc: np.ndarray = empty):
        return (res, sc, tc) if return_correspondences else res

    if len(S) < 3 or len(Tt) < 3:
        res = failed_result(
            0, f"fpfh_register needs >= 3 points per cloud, got {len(S)} and {len(Tt)}"
        )
        res.T = Tp.copy()
        return out(res)
    S = S @ Tp[:dim, :dim].T + Tp[:dim, 3]
    Sv = voxelize_points(S, np.zeros((len(S), 0), np.float32), vs).points
    Tv = voxelize_points(Tt, np.zeros((len(Tt), 0), np.float32), vs).points
    if len(Sv) < 3 or len(Tv) < 3:
        res = failed_result(
            0,
            f"fpfh_register needs >= 3 voxels per cloud at voxel_size {vs}, "
            f"got {len(Sv)} and {len(Tv)}",
        )
        res.T = Tp.copy()
        return out(res)
    # The source sensor sits at the prior's translation once the source is in the prior frame.
    fs = fpfh_features(Sv, vs, dim, viewpoint=Tp[:3, 3].copy())
    ft = fpfh_features(Tv, vs, dim)
    t1 = time.perf_counter()
    cand = feature_correspondences(fs, ft, k=top_k)
    corr = nearest_only(cand)
    t2 = time.perf_counter()
    src_c, tgt_c = Sv[corr[:, 0]], Tv[corr[:, 1]]
    tau = ransac_cfg.inlier_threshold_voxels * vs
    # The prior gate and position prior (``ransac_cfg``) act only where a prior is given.
    if T_prior is None:
        res = solve(Sv[cand[:, 0]], Tv[cand[:, 1]], dim, tau, without_prior(ransac_cfg))
    else:
        res = solve(Sv[cand[:, 0]], Tv[cand[:, 1]], dim, tau, ransac_cfg, Tp[:dim, 3])
    T_corr = res.T
    if icp_cfg.enabled and res.ok:
        T_corr = icp(Sv, Tv, T_corr, icp_cfg, dim)
    inl = residual_inliers(src_c, tgt_c, T_corr, tau) if res.ok else res.inliers
    n = int(inl.sum())
    full = SolverResult(
        T=T_corr @ Tp,
        inliers=inl,
        inlier_ratio=n / max(1, len(inl)),
        num_inliers=n,
        iterations=res.iterations,
        ok=res.ok,
        reason=res.reason,
    )
    if timings is not None:
        timings.update(network=t1 - t0, matching=t2 - t1, solver=time.perf_counter() - t2)
    return out(full, src_c, tgt_c)


def prior_only(T_prior: np.ndarray) -> SolverResult:
    """The "GNSS prior alone" row: the prior as the estimate, no correspondences."""
    T = np.asarray(T_prior, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise DiregInputError(f"T_prior must be a finite 4x4 matrix, got shape {T.shape}")
    return SolverResult(
        T=T.copy(),
        inliers=np.zeros(0, bool),
        inlier_ratio=0.0,
        num_inliers=0,
        iterations=0,
        ok=True,
        reason="prior only",
    )
