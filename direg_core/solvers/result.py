"""The one result type of every pose solver, plus the input checks the solvers share."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from direg_core.errors import DiregInputError
from direg_core.grid import column_bounds


@dataclass
class SolverResult:
    """Outcome of a robust pose solver over K putative correspondences.

    ``T`` is the 4x4 ``T_target_from_source`` that maps the solver's *input* source points onto
    the target points (with a prior-moved source, this is the correction, not the full pose).
    ``inliers`` (K,) bool marks correspondences with ``||T p - q|| < threshold`` under ``T``;
    ``inlier_ratio = num_inliers / K`` (0 when K = 0). ``iterations`` is the number of hypotheses
    drawn (2-D) or the maximum allowed (3-D: open3d does not report how many it ran).
    ``ok`` is False when no pose could be estimated (too few correspondences, degenerate points,
    no valid sample); then ``T`` is the identity, i.e. "keep the prior", and ``reason`` says why.
    ``ambiguity`` (2-D only, NaN where the solver cannot tell) is the inlier count of the best
    hypothesis that is a *different* pose (``ransac.distinct_m`` / ``distinct_deg`` from the chosen
    one) over the chosen hypothesis's count (both less the position prior's cost where
    ``ransac.prior_sigma_m`` scores one; floored at 0): near 1 when a rival pose explains the
    correspondences as well (a slide along periodic structure), near 0 for a unique pose.
    Quality gates (minimum inliers / ratio) belong to the caller (``RegistrarConfig``).
    """

    T: np.ndarray
    inliers: np.ndarray
    inlier_ratio: float
    num_inliers: int
    iterations: int
    ok: bool = True
    reason: str = ""
    ambiguity: float = float("nan")
    # The best rival hypotheses (``ransac.num_rivals``, best first, each distinct from the chosen
    # pose and from the ones before it) as poses of the input points (unrefined; empty: no rival,
    # 3-D).
    T_rivals: tuple[np.ndarray, ...] = ()


def failed_result(num_correspondences: int, reason: str, iterations: int = 0) -> SolverResult:
    """Identity pose, no inliers, ``ok=False`` with ``reason``."""
    return SolverResult(
        T=np.eye(4),
        inliers=np.zeros(num_correspondences, bool),
        inlier_ratio=0.0,
        num_inliers=0,
        iterations=iterations,
        ok=False,
        reason=reason,
    )


def as_points(arr: object, name: str, dim: int, allow_extra_z: bool = False) -> np.ndarray:
    """``arr`` as a finite float64 (K, dim) array, or ``DiregInputError`` naming ``name``.

    With ``allow_extra_z`` a (K, 3) array is accepted for dim = 2 and its z column dropped (``Scan``
    points carry z = 0 for planar radar).
    """
    if dim not in (2, 3):
        raise DiregInputError(f"dim must be 2 or 3, got {dim!r}")
    try:
        a = np.asarray(arr, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise DiregInputError(f"{name} is not a numeric array: {e}") from None
    if a.ndim != 2 or not (a.shape[1] == dim or (allow_extra_z and dim == 2 and a.shape[1] == 3)):
        want = f"(K, {dim})" + (" or (K, 3)" if allow_extra_z and dim == 2 else "")
        raise DiregInputError(f"{name} must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise DiregInputError(f"{name} contains NaN or inf")
    return a[:, :dim]


def check_pair(
    src: object,
    tgt: object,
    dim: int,
    src_name: str = "src_corr_pts",
    tgt_name: str = "tgt_corr_pts",
) -> tuple[np.ndarray, np.ndarray]:
    """Validate row-aligned correspondence points (same K, D = dim columns)."""
    P = as_points(src, src_name, dim, allow_extra_z=True)
    Q = as_points(tgt, tgt_name, dim, allow_extra_z=True)
    if len(P) != len(Q):
        raise DiregInputError(
            f"{src_name} and {tgt_name} must be row-aligned correspondences; "
            f"got {len(P)} and {len(Q)} rows"
        )
    return P, Q


def check_threshold(threshold: float, name: str = "threshold") -> float:
    """A finite positive inlier threshold (metres)."""
    try:
        t = float(threshold)
    except (TypeError, ValueError):
        raise DiregInputError(f"{name} must be a number, got {threshold!r}") from None
    if not np.isfinite(t) or t <= 0:
        raise DiregInputError(f"{name} must be a finite number > 0 (metres), got {threshold!r}")
    return t


def residual_inliers(P: np.ndarray, Q: np.ndarray, T: np.ndarray, threshold: float) -> np.ndarray:
    """(K,) bool: ``||T p - q|| < threshold`` (strict, like ``metrics.inlier_ratio``)."""
    D = P.shape[1]
    r = P @ T[:D, :D].T + T[:D, 3] - Q
    return np.einsum("ij,ij->i", r, r) < threshold * threshold


def is_degenerate(P: np.ndarray, Q: np.ndarray) -> str:
    """Non-empty reason when either point set coincides (no rotation is observable)."""
    for name, X in (("source", P), ("target", Q)):
        if len(X) == 0:
            continue
        lo, hi = column_bounds(X)
        if float(np.max(hi - lo)) < 1e-9:
            return f"degenerate input: all {name} correspondence points coincide"
    return ""
