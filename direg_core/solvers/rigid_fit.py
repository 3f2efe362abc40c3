"""Weighted least-squares rigid fit (Kabsch / Umeyama without scale) in 2-D or 3-D."""

from __future__ import annotations

import math

import numpy as np

from direg_core.errors import DiregInputError
from direg_core.solvers.result import as_points
from direg_core.transforms import from_rt


def rigid_fit(src: np.ndarray, tgt: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """4x4 ``T`` minimising ``sum_i w_i ||R src_i + t - tgt_i||^2`` over rotations R (det +1).

    ``src``, ``tgt``: (K, D) row-aligned, D = 2 or 3 (2-D results are embedded: rotation about z,
    zero z translation). ``weights``: (K,) non-negative, default all ones. Needs K >= 2 points with
    positive weight (2 distinct points fix an SE(2) pose; 3 non-collinear ones an SE(3) pose; a
    degenerate set still returns a valid rigid transform, just not a unique one).
    """
    src = np.asarray(src)
    if src.ndim != 2 or src.shape[1] not in (2, 3):
        raise DiregInputError(f"rigid_fit: src must be (K, 2) or (K, 3), got {src.shape}")
    D = src.shape[1]
    P = as_points(src, "src", D)
    Q = as_points(tgt, "tgt", D)
    if len(P) != len(Q):
        raise DiregInputError(
            f"rigid_fit: src and tgt must have the same rows, got {len(P)} and {len(Q)}"
        )
    if weights is None:
        w = np.ones(len(P))
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if len(w) != len(P) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise DiregInputError(f"rigid_fit: weights must be {len(P)} finite non-negative values")
    wsum = float(w.sum())
    if np.count_nonzero(w) < 2 or wsum <= 0:
        raise DiregInputError(
            f"rigid_fit needs at least 2 points with positive weight, got {np.count_nonzero(w)}"
        )
    return fit_checked(P, Q, w / wsum)


def fit_checked(P: np.ndarray, Q: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """``rigid_fit`` of arrays it would accept, without its checks (the solvers' refits, on
    points they validated): ``P``, ``Q`` (K, D) float64, ``w`` weights summing to 1 (None: equal).
    In 2-D the rotation is closed-form, the angle of the summed cross and dot products of the
    centred points: what the SVD gives, without it."""
    D = P.shape[1]
    pc, qc = (P.mean(0), Q.mean(0)) if w is None else (w @ P, w @ Q)
    Pc, Qc = P - pc, Q - qc
    if w is not None:
        Pc = Pc * w[:, None]
    if D == 2:
        cross = float(Pc[:, 0] @ Qc[:, 1] - Pc[:, 1] @ Qc[:, 0])
        dot = float(Pc[:, 0] @ Qc[:, 0] + Pc[:, 1] @ Qc[:, 1])
        ang = math.atan2(cross, dot)
        c, s = math.cos(ang), math.sin(ang)
        R = np.array([[c, -s], [s, c]])
    else:
        U, _, Vt = np.linalg.svd(Pc.T @ Qc)  # cross-covariance, D x D
        # Reflection fix (Umeyama 1991): flip the weakest axis if the best orthogonal map has
        # det -1.
        S = np.eye(D)
        S[-1, -1] = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
        R = Vt.T @ S @ U.T
    return from_rt(R, qc - R @ pc)
