"""Trajectory errors as evo computes them (``evo_ape --align``): positions after the rigid
(SE(2), no scale) alignment that fits them best to the ground truth; and TUM trajectory files."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from direg_core.solvers.rigid_fit import rigid_fit


def align_se2(est_xy: np.ndarray, gt_xy: np.ndarray) -> np.ndarray:
    """4x4 rigid transform (rotation about z) mapping ``est_xy`` (n, 2) onto ``gt_xy`` best
    (least squares)."""
    return rigid_fit(np.asarray(est_xy, float), np.asarray(gt_xy, float))


def ate(est_xy: np.ndarray, gt_xy: np.ndarray, align: bool = True) -> dict[str, float]:
    """Absolute trajectory error of positions (m): RMSE, mean, median, max over the rows."""
    est = np.asarray(est_xy, float)[:, :2]
    gt = np.asarray(gt_xy, float)[:, :2]
    if not len(est):
        return {
            "rmse": float("nan"),
            "mean": float("nan"),
            "median": float("nan"),
            "max": float("nan"),
        }
    if align and len(est) >= 2:
        T = align_se2(est, gt)
        est = est @ T[:2, :2].T + T[:2, 3]
    e = np.linalg.norm(est - gt, axis=1)
    return {
        "rmse": float(np.sqrt((e**2).mean())),
        "mean": float(e.mean()),
        "median": float(np.median(e)),
        "max": float(e.max()),
    }


def write_tum(path: Path, stamps_ns: np.ndarray, poses: np.ndarray) -> Path:
    """TUM trajectory: ``stamp x y z qx qy qz qw`` per line (stamp in s; planar poses: z = 0 and
    a rotation about z), as evo, rpg_trajectory_evaluation and most SLAM tools read it."""
    half = np.asarray(poses, float)[:, 2] / 2
    rows = np.column_stack(
        [
            np.asarray(stamps_ns, np.int64) / 1e9,
            poses[:, 0],
            poses[:, 1],
            np.zeros(len(poses)),
            np.zeros(len(poses)),
            np.zeros(len(poses)),
            np.sin(half),
            np.cos(half),
        ]
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, rows, fmt=["%.9f"] + ["%.6f"] * 7, header="timestamp tx ty tz qx qy qz qw")
    return path


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(stamps in s, (n, 3) x, y, yaw) of a planar TUM file written by ``write_tum``."""
    rows = np.loadtxt(path, ndmin=2)
    yaw = 2 * np.arctan2(rows[:, 6], rows[:, 7])
    return rows[:, 0], np.column_stack(
        [rows[:, 1], rows[:, 2], (yaw + np.pi) % (2 * np.pi) - np.pi]
    )
