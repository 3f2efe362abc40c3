"""Solve a ``PoseGraph`` with GTSAM: Levenberg-Marquardt from the GNSS poses, the GNSS fixes
under the receiver's error model (``align.gnss_model``), registration edges under a robust kernel
(``align.robust_kernel``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from direg_core.errors import DiregError
from direg_core.mapping.config import AlignConfig
from direg_core.mapping.gnss import add_gnss_factors, bias_key
from direg_core.mapping.graph import PoseGraph, between


@dataclass
class Solution:
    poses: np.ndarray  # (n, 3)
    iterations: int
    error_initial: float  # the graph's (robust) cost at the start and at the end
    error_final: float
    edge_weight: np.ndarray  # (m,) the kernel's weight of each edge at the solution (1: trusted)
    gnss_bias: np.ndarray  # (drives, 3) each drive's estimated GNSS bias (0 for independent fixes)


def _gtsam() -> Any:
    try:
        import gtsam
    except ImportError as e:  # pragma: no cover - gtsam is a dependency
        raise DiregError("direg align needs GTSAM: pip install gtsam") from e
    return gtsam


def kernel_weight(r: np.ndarray, cfg: AlignConfig) -> np.ndarray:
    """IRLS weight of whitened residual norms ``r`` under the configured kernel."""
    k = cfg.kernel_width
    if cfg.robust_kernel == "cauchy":
        return 1.0 / (1.0 + (r / k) ** 2)
    if cfg.robust_kernel == "huber":
        return np.minimum(1.0, k / np.maximum(r, 1e-12))
    return np.ones_like(r)


def whitened_residuals(graph: PoseGraph, poses: np.ndarray) -> np.ndarray:
    """(m,) Mahalanobis norms of the edges' errors at ``poses``."""
    if not len(graph.edges):
        return np.zeros(0)
    i, j = graph.edges.T
    e = between(graph.z, between(poses[i], poses[j]))
    return np.sqrt(np.maximum(np.einsum("mi,mij,mj->m", e, graph.information, e), 0.0))


def solve(graph: PoseGraph, cfg: AlignConfig) -> Solution:
    gtsam = _gtsam()
    noise = gtsam.noiseModel
    factors = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, p in enumerate(graph.initial):
        values.insert(k, gtsam.Pose2(*p))
    if cfg.gnss_model == "gauss_markov":
        add_gnss_factors(gtsam, factors, values, graph, cfg)
    else:
        gnss = noise.Gaussian.Information(graph.prior_information)
        for k, q in enumerate(graph.prior):
            factors.add(gtsam.PriorFactorPose2(k, gtsam.Pose2(*q), gnss))
    kernel = None
    if cfg.robust_kernel == "cauchy":
        kernel = noise.mEstimator.Cauchy.Create(cfg.kernel_width)
    elif cfg.robust_kernel == "huber":
        kernel = noise.mEstimator.Huber.Create(cfg.kernel_width)
    for (i, j), z, info in zip(graph.edges, graph.z, graph.information, strict=True):
        model = noise.Gaussian.Information(info)
        if kernel is not None:
            model = noise.Robust.Create(kernel, model)
        factors.add(gtsam.BetweenFactorPose2(int(i), int(j), gtsam.Pose2(*z), model))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.max_iterations)
    opt = gtsam.LevenbergMarquardtOptimizer(factors, values, params)
    before = factors.error(values)
    result = opt.optimize()
    poses = np.array(
        [[p.x(), p.y(), p.theta()] for p in (result.atPose2(k) for k in range(len(graph)))]
    )
    poses = poses.reshape(-1, 3)
    bias = np.zeros((len(graph.drive_names), 3))
    if cfg.gnss_model == "gauss_markov":
        for d in np.unique(graph.drive):
            bias[d] = result.atVector(bias_key(gtsam, int(d)))
    return Solution(
        poses,
        int(opt.iterations()),
        float(before),
        float(factors.error(result)),
        kernel_weight(whitened_residuals(graph, poses), cfg),
        bias,
    )
