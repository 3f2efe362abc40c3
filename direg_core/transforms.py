"""Rigid transforms as 4x4 homogeneous matrices.

Convention everywhere: ``T_a_from_b`` maps points expressed in frame b into frame a,
``p_a = T_a_from_b[:3, :3] @ p_b + T_a_from_b[:3, 3]``. 2-D (SE(2)) poses are embedded in 4x4
matrices (rotation about z, zero z translation) so that one type serves D = 2 and D = 3.
"""

from __future__ import annotations

import numpy as np


def se2(x: float, y: float, yaw: float) -> np.ndarray:
    """4x4 matrix of the planar pose (x, y, yaw [rad])."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3], T[1, 3] = x, y
    return T


def yaw_of(T: np.ndarray) -> float:
    """Heading (rad) of the rotation part about z."""
    return float(np.arctan2(T[1, 0], T[0, 0]))


def from_rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 from a DxD rotation and a D translation (D = 2 or 3)."""
    D = R.shape[0]
    T = np.eye(4)
    T[:D, :D] = R
    T[:D, 3] = t
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    R, t = T[:3, :3], T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ t
    return Ti


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T to points of shape (N, D), D = 2 (planar, z = 0) or 3."""
    D = points.shape[1]
    return points @ T[:D, :D].T + T[:D, 3]


def mean_pose(Ts: list[np.ndarray], weights: list[float]) -> np.ndarray:
    """Weighted mean of nearby rigid transforms: the translations' weighted mean and the
    rotation nearest (in the Frobenius norm, by SVD) to the rotations' weighted sum, the
    chordal L2 mean, which serves SE(2) embedded in 4x4 and SE(3) alike."""
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    U, _, Vt = np.linalg.svd(sum(wi * T[:3, :3] for wi, T in zip(w, Ts)))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return from_rt(R, sum(wi * T[:3, 3] for wi, T in zip(w, Ts)))


def rotation_about_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """3x3 rotation matrix (Rodrigues) about a unit axis."""
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def rotation_error_deg(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Geodesic angle (deg) between the rotations of two transforms."""
    R = T_est[:3, :3].T @ T_gt[:3, :3]
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def translation_error(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Euclidean distance (m) between the translations of two transforms."""
    return float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))


def is_rigid(T: np.ndarray, atol: float = 1e-4) -> bool:
    """True if T is a finite 4x4 rigid transform (orthonormal rotation, det +1, last row
    0 0 0 1)."""
    T = np.asarray(T)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (
        np.allclose(R.T @ R, np.eye(3), atol=atol)
        and abs(np.linalg.det(R) - 1) < atol
        and np.allclose(T[3], [0, 0, 0, 1], atol=atol)
    )
