"""Pose solvers over putative correspondences: RANSAC (2-D SE(2), 3-D open3d), rigid fit, ICP."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from direg_core.config import RansacConfig
from direg_core.errors import DiregInputError
from direg_core.solvers.icp import icp
from direg_core.solvers.ransac2d import ransac_2d
from direg_core.solvers.ransac3d import ransac_3d
from direg_core.solvers.result import SolverResult
from direg_core.solvers.rigid_fit import rigid_fit

__all__ = [
    "SolverResult",
    "icp",
    "ransac_2d",
    "ransac_3d",
    "rigid_fit",
    "solve",
    "solve_many",
    "uses_torch_ransac",
]


def solve(
    src_corr_pts: np.ndarray,
    tgt_corr_pts: np.ndarray,
    dim: int,
    threshold: float,
    cfg: RansacConfig,
    anchor: np.ndarray | None = None,
) -> SolverResult:
    """RANSAC pose ``T_target_from_source`` of row-aligned correspondences, dispatching on ``dim``.

    dim = 2: ``ransac_2d`` (2-point SE(2), numpy); dim = 3: ``ransac_3d`` (open3d, 3-point).
    ``threshold`` is tau_1 in metres (``cfg.inlier_threshold_voxels * voxel_size``); ``anchor``:
    the source sensor's position in the input frame, for ``cfg.prior_sigma_m`` (2-D only).
    """
    if dim == 2:
        return ransac_2d(src_corr_pts, tgt_corr_pts, threshold, cfg, anchor)
    if dim == 3:
        return ransac_3d(src_corr_pts, tgt_corr_pts, threshold, cfg)
    raise DiregInputError(f"dim must be 2 or 3 (voxel.dim), got {dim!r}")


def uses_torch_ransac(cfg: RansacConfig, dim: int, device: str) -> bool:
    """Whether ``solve_many`` runs the batched torch RANSAC: 2-D only; ``ransac.backend`` "torch",
    or "auto" on a CUDA device (on a CPU the numpy solver is faster: ``bench.perf.solvers``)."""
    if dim != 2 or cfg.backend == "numpy":
        return False
    return cfg.backend == "torch" or str(device).startswith("cuda")


def solve_many(
    problems: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray | None]],
    dim: int,
    threshold: float,
    cfg: RansacConfig,
    device: str = "cpu",
) -> list[SolverResult]:
    """``[solve(src, tgt, dim, threshold, cfg, anchor) for src, tgt, anchor in problems]``; in
    2-D on the batched torch solver where ``uses_torch_ransac`` says so (the same poses)."""
    if uses_torch_ransac(cfg, dim, device):
        from direg_core.solvers.ransac2d_batch import ransac_2d_batch

        return ransac_2d_batch(problems, threshold, cfg, device)
    return [solve(src, tgt, dim, threshold, cfg, anchor) for src, tgt, anchor in problems]
