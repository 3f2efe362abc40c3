"""The result of registering one pair (``Registrar.register`` / ``register_many``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from direg_core.voxelize import Voxels


@dataclass
class Registration:
    """Result of registering one pair.

    ``T_target_from_source`` is the full estimate (correction @ prior). ``correspondences`` index
    ``source_voxels`` / ``target_voxels``; the source voxels' points are expressed in the prior
    frame (after ``T_prior``), so ``T_correction`` aligns them with the target voxels.
    """

    T_target_from_source: np.ndarray
    T_correction: np.ndarray
    inlier_ratio: float
    num_correspondences: int
    correspondences: np.ndarray
    inliers: np.ndarray
    source_voxels: Voxels | None
    target_voxels: Voxels | None
    runtime_s: float
    ok: bool
    reason: str = ""
    timings: dict[str, float] = field(default_factory=dict)
    # Forward-backward check (``register_many(check_cycle=True)``): how far the forward correction
    # composed with the target->source one is from identity; NaN when not checked.
    cycle_error_m: float = float("nan")
    cycle_error_deg: float = float("nan")
    ransac_iterations: int = 0  # samples RANSAC drew for the forward pose
    # The forward RANSAC's rival-pose support over the chosen pose's (``SolverResult.ambiguity``;
    # NaN in 3-D) and the rival poses as full poses (``SolverResult.T_rivals``, prior included).
    ambiguity: float = float("nan")
    T_rivals_target_from_source: tuple[np.ndarray, ...] = ()
    # Of registrar.views' views, how many do not agree with the kept pose (a failed view counts):
    # a pose all views agree on is rarely a slide (docs/RESULTS.md, 2026-12-25); 0 with one view.
    views_disagreeing: int = 0

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def failed_registration(T_prior: np.ndarray, reason: str, runtime_s: float = 0.0) -> Registration:
    """A failed result that keeps the prior as its pose (callers must check ``ok``)."""
    return Registration(
        T_target_from_source=T_prior.copy(),
        T_correction=np.eye(4),
        inlier_ratio=0.0,
        num_correspondences=0,
        correspondences=np.zeros((0, 2), np.int64),
        inliers=np.zeros(0, bool),
        source_voxels=None,
        target_voxels=None,
        runtime_s=runtime_s,
        ok=False,
        reason=reason,
    )
