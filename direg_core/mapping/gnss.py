"""The GNSS fixes of a pose graph under the receiver's error model, as GTSAM factors.

A consumer receiver's error is a constant bias per drive plus a first-order Gauss-Markov walk
(std ``walk``, correlation time ``tau``; ``direg_core/sim/gnss.py`` simulates exactly that). The
walk's precision over one drive's fixes is tridiagonal, so the exact prior is a chain: per drive
a bias variable ``b`` (prior N(0, bias²)), and per fix the residual ``r_k = fix_k - pose_k - b``
(world x, y and yaw) with ``r_0 ~ N(0, walk²)`` and ``r_k - a_k r_{k-1} ~ N(0, walk² (1 - a_k²))``,
``a_k = exp(-dt_k / tau)``. Unlike one inflated independent prior per fix, it knows that
neighbouring fixes of one drive share their error while two drives' errors differ. It is the
``align.gnss_model=gauss_markov`` option, not the default: on the default simulated fleet the
inflated priors give the better map (docs/RESULTS.md, 2026-12-20).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from direg_core.mapping.config import AlignConfig
from direg_core.mapping.graph import PoseGraph, wrap


@dataclass(frozen=True)
class GnssErrorModel:
    """Per axis (x, y, yaw: m, m, rad): bias std, walk std, walk correlation time (s)."""

    bias: np.ndarray
    walk: np.ndarray
    tau: np.ndarray

    @staticmethod
    def of(cfg: AlignConfig) -> GnssErrorModel:
        m, d = cfg.gnss_bias_m, np.radians(cfg.gnss_bias_deg)
        w, wd = cfg.gnss_walk_m, np.radians(cfg.gnss_walk_deg)
        return GnssErrorModel(
            np.array([m, m, d]),
            np.array([w, w, wd]),
            np.array([cfg.gnss_tau_s, cfg.gnss_tau_s, cfg.gnss_heading_tau_s]),
        )

    @property
    def total(self) -> np.ndarray:
        """Std of one fix's whole error, per axis."""
        return np.hypot(self.bias, self.walk)


@dataclass
class FixChain:
    """The chain's terms: fix ``k`` with its predecessor ``prev[k]`` (-1 for a drive's first),
    the walk's pull ``a`` (k, 3) towards it, and the std of the innovation (k, 3)."""

    prev: np.ndarray
    a: np.ndarray
    sigma: np.ndarray


def fix_chain(graph: PoseGraph, model: GnssErrorModel) -> FixChain:
    """Each drive's fixes in time order, as chain terms (see the module's doc)."""
    n = len(graph)
    prev = np.full(n, -1, np.int64)
    order = np.lexsort((graph.stamp, graph.drive))
    same = graph.drive[order][1:] == graph.drive[order][:-1]
    prev[order[1:][same]] = order[:-1][same]
    dt = np.zeros(n)
    has = prev >= 0
    dt[has] = np.maximum(graph.stamp[has] - graph.stamp[prev[has]], 0) / 1e9
    a = np.where(has[:, None], np.exp(-dt[:, None] / np.maximum(model.tau, 1e-9)), 0.0)
    sigma = model.walk * np.sqrt(np.maximum(1.0 - a**2, 1e-12))
    return FixChain(prev, a, sigma)


def fix_residuals(graph: PoseGraph, poses: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """(n, 3) ``fix - pose - bias[drive]`` in world x, y and wrapped yaw."""
    r = graph.prior - poses - bias[graph.drive]
    r[:, 2] = wrap(r[:, 2])
    return r


def chain_innovations(
    graph: PoseGraph, poses: np.ndarray, bias: np.ndarray, chain: FixChain
) -> np.ndarray:
    """(n, 3) whitened innovations of the walk: ``(r_k - a_k r_prev) / sigma_k``."""
    r = fix_residuals(graph, poses, bias)
    before = np.where((chain.prev >= 0)[:, None], r[np.maximum(chain.prev, 0)], 0.0)
    return (r - chain.a * before) / chain.sigma


def _world_jacobian(theta: float) -> np.ndarray:
    """d(world x, y, yaw) / d(Pose2 perturbation on the right) at heading ``theta``."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def bias_key(gtsam: Any, drive: int) -> int:
    return int(gtsam.symbol("b", drive))


def add_gnss_factors(
    gtsam: Any, factors: Any, values: Any, graph: PoseGraph, cfg: AlignConfig
) -> None:
    """The chain's factors into ``factors`` and each drive's bias (0) into ``values``; pose
    variable k is vertex k."""
    model = GnssErrorModel.of(cfg)
    chain = fix_chain(graph, model)
    noise = gtsam.noiseModel
    for d in np.unique(graph.drive):
        values.insert(bias_key(gtsam, int(d)), np.zeros(3))
        factors.add(
            gtsam.PriorFactorVector(
                bias_key(gtsam, int(d)), np.zeros(3), noise.Diagonal.Sigmas(model.bias)
            )
        )
    for k in range(len(graph)):
        j = int(chain.prev[k])
        b = bias_key(gtsam, int(graph.drive[k]))
        fix, a = graph.prior[k], chain.a[k]
        sigmas = noise.Diagonal.Sigmas(chain.sigma[k])
        if j < 0:
            factors.add(gtsam.CustomFactor(sigmas, [k, b], _first_error(fix)))
        else:
            factors.add(gtsam.CustomFactor(sigmas, [k, j, b], _step_error(fix, graph.prior[j], a)))


def _residual(fix: np.ndarray, pose: Any, bias: np.ndarray) -> np.ndarray:
    r = fix - np.array([pose.x(), pose.y(), pose.theta()]) - bias
    r[2] = wrap(r[2])
    return r


def _first_error(fix: np.ndarray) -> Any:
    def error(this: Any, v: Any, H: list[np.ndarray] | None) -> np.ndarray:
        k, b = this.keys()
        pose = v.atPose2(k)
        if H is not None:
            H[0] = -_world_jacobian(pose.theta())
            H[1] = -np.eye(3)
        return _residual(fix, pose, v.atVector(b))

    return error


def _step_error(fix: np.ndarray, fix_prev: np.ndarray, a: np.ndarray) -> Any:
    def error(this: Any, v: Any, H: list[np.ndarray] | None) -> np.ndarray:
        k, j, b = this.keys()
        pose, before, bias = v.atPose2(k), v.atPose2(j), v.atVector(b)
        if H is not None:
            H[0] = -_world_jacobian(pose.theta())
            H[1] = a[:, None] * _world_jacobian(before.theta())
            H[2] = -(1.0 - a)[:, None] * np.eye(3)
        return _residual(fix, pose, bias) - a * _residual(fix_prev, before, bias)

    return error
