"""The solvers' last stage: least-squares refits of a RANSAC pose on its inliers."""

from __future__ import annotations

import numpy as np

from direg_core.config import RansacConfig
from direg_core.solvers.result import residual_inliers
from direg_core.solvers.rigid_fit import fit_checked

REFINE_ROUNDS = 3


def refine_staged(
    P: np.ndarray, Q: np.ndarray, T: np.ndarray, tau: float, cfg: RansacConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The solvers' last stage: ``refine`` at each ``cfg.refine_thresholds`` multiple of ``tau``
    in turn (nothing when ``cfg.refine`` is off); returns the pose and its inliers within ``tau``
    (the inlier ratio is defined at tau_1 whatever the stages were)."""
    if cfg.refine:
        for f in cfg.refine_thresholds:
            T, _ = refine(P, Q, T, residual_inliers(P, Q, T, f * tau), f * tau)
    return T, residual_inliers(P, Q, T, tau)


def refine(
    P: np.ndarray,
    Q: np.ndarray,
    T: np.ndarray,
    inliers: np.ndarray,
    tau: float,
    rounds: int = REFINE_ROUNDS,
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares refit on the inliers, then recompute them; repeated up to ``rounds`` times.

    A minimal sample's pose carries the noise of 2-3 points; the refit averages it over all
    inliers, which is what brings RRE under 1 deg. A refit that loses more
    than half of the inliers (a fit dragged by a structured outlier group) is not taken.
    """
    for _ in range(rounds):
        n = int(inliers.sum())
        if n < P.shape[1]:
            break
        T_new = fit_checked(P[inliers], Q[inliers])
        inl_new = residual_inliers(P, Q, T_new, tau)
        if inl_new.sum() < max(P.shape[1], n // 2):
            break
        same = np.array_equal(inl_new, inliers)
        T, inliers = T_new, inl_new
        if same:
            break
    return T, inliers
