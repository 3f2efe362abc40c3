"""The registration libraries a robotics engineer would try instead, as evaluation methods.

- **KISS-Matcher** (pip ``kiss-matcher``): global registration from its own FPFH-style
  features, its graph-theoretic outlier pruning and GNC-TLS solver. It searches globally,
  like FPFH + RANSAC: the source enters in the prior frame and the prior is not used beyond that.
  ``voxel_size`` is the one parameter its documentation asks to set; it gets the pipeline's
  (0.5 m radar, 5 cm 3DMatch), and the rest keeps the library's defaults. On 40 validation pairs
  of the default world, voxel sizes of 0.5, 1, 2, 3 and 4 m all registered none (2026-12-18): a
  radar scan of ~240 planar points is too sparse for its normals and descriptors.
- **small_gicp** (pip ``small-gicp``): local GICP from the pair's prior, the library's
  one-call ``align`` (downsampling, covariances, k-d tree, Gauss-Newton).
  ``downsampling_resolution`` is the pipeline's voxel size. ``max_correspondence_distance`` runs
  coarse to fine through the schedule the GNSS + ICP row uses (``icp_stages``, 4-2-1 m for
  radar): a consumer-GNSS prior is metres off, beyond one fixed radius.

Both are optional (``pip install direg[peers]``). ``peer_method`` raises a ``DiregInputError``
naming the package where one is missing, and ``missing_peer`` says so without raising, for the
tables' "not installed" rows. In 2-D their 3-D poses are projected to SE(2): the yaw of the
rotation and the x / y of the translation.
"""

from __future__ import annotations

import importlib.util

import numpy as np

from direg_core.cloud import ScanPair
from direg_core.config import DiregConfig
from direg_core.errors import DiregInputError
from direg_core.evaluation.evaluate import Method, icp_stages
from direg_core.transforms import apply, se2

PEERS = {"kiss-matcher": "kiss_matcher", "small-gicp": "small_gicp"}
NO_CORRESPONDENCES = (np.zeros((0, 3)), np.zeros((0, 3)))


def missing_peer(name: str) -> str | None:
    """Why peer ``name`` cannot run here (``"not installed: pip install ..."``), else None."""
    if name not in PEERS:
        raise DiregInputError(f"unknown peer method {name!r}; one of {', '.join(PEERS)}")
    if importlib.util.find_spec(PEERS[name]) is None:
        return f"not installed: pip install {name} (or direg[peers])"
    return None


def _planar(T: np.ndarray, dim: int) -> np.ndarray:
    """A 3-D pose as the solver of a ``dim``-D pipeline would give it."""
    if dim == 3:
        return T
    return se2(float(T[0, 3]), float(T[1, 3]), float(np.arctan2(T[1, 0], T[0, 0])))


def _clouds(pair: ScanPair, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(source in the prior frame, target) as (N, 3) float64."""
    src = apply(pair.T_prior, pair.source.points[:, :3])
    tgt = pair.target.points[:, :3]
    if dim == 2:
        src, tgt = src.copy(), tgt.copy()
        src[:, 2] = tgt[:, 2] = 0.0
    return src, tgt


def kiss_matcher_method(cfg: DiregConfig) -> Method:
    import kiss_matcher

    vs, dim = float(cfg.voxel.voxel_size), cfg.voxel.dim

    def run(pair: ScanPair) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        src, tgt = _clouds(pair, dim)
        matcher = kiss_matcher.KISSMatcher(kiss_matcher.KISSMatcherConfig(voxel_size=vs))
        sol = matcher.estimate(src.astype(np.float32), tgt.astype(np.float32))
        T = np.eye(4)
        if sol.valid:  # else the prior stays the answer, as a failed RANSAC leaves it
            T[:3, :3], T[:3, 3] = np.asarray(sol.rotation), np.asarray(sol.translation).ravel()
        return _planar(T, dim) @ pair.T_prior, *NO_CORRESPONDENCES

    return run


def small_gicp_method(cfg: DiregConfig) -> Method:
    import small_gicp

    vs, dim = float(cfg.voxel.voxel_size), cfg.voxel.dim
    stages = icp_stages(cfg)

    def run(pair: ScanPair) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        src, tgt = _clouds(pair, dim)
        T = np.eye(4)
        for d in stages:
            res = small_gicp.align(
                tgt,
                src,
                T,
                registration_type="GICP",
                downsampling_resolution=vs,
                max_correspondence_distance=float(d),
            )
            T = _planar(np.asarray(res.T_target_source), dim)
        return T @ pair.T_prior, *NO_CORRESPONDENCES

    return run


def peer_method(name: str, cfg: DiregConfig) -> Method:
    """Peer ``name`` as an evaluation method (``DiregInputError`` if it is not installed)."""
    why = missing_peer(name)
    if why:
        raise DiregInputError(f"--method {name}: {why}")
    return kiss_matcher_method(cfg) if name == "kiss-matcher" else small_gicp_method(cfg)
