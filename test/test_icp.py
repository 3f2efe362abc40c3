"""Point-to-point ICP: 2-D (here) and 3-D (open3d)."""

from __future__ import annotations

import numpy as np
import pytest

from direg_core.config import IcpConfig
from direg_core.errors import DiregInputError
from direg_core.solvers import icp
from direg_core.transforms import (
    from_rt,
    rotation_about_axis,
    rotation_error_deg,
    se2,
    translation_error,
)


def planar_structure(rng: np.random.Generator) -> np.ndarray:
    """Radar-like 2-D points: two guardrails, a corner, a few pole clusters (metres)."""

    def seg(a, b, n):
        u = rng.random((n, 1))
        return np.asarray(a) * (1 - u) + np.asarray(b) * u

    parts = [
        seg([-30, -6], [30, -6], 300),
        seg([-30, 7], [0, 7], 150),
        seg([0, 7], [0, 15], 40),
        seg([10, 7], [25, 12], 80),
    ]
    parts += [
        np.asarray(c) + rng.normal(0, 0.2, (8, 2)) for c in [(-20, 2), (-5, -3), (12, 3), (20, -2)]
    ]
    return np.vstack(parts)


def box_room(rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    """3-D points on a floor, two walls and a box (metres)."""
    k = n // 4
    floor = np.c_[rng.uniform(-2, 2, (k, 2)), np.zeros(k)]
    wall_a = np.c_[rng.uniform(-2, 2, k), np.full(k, 2.0), rng.uniform(0, 2.5, k)]
    wall_b = np.c_[np.full(k, -2.0), rng.uniform(-2, 2, k), rng.uniform(0, 2.5, k)]
    box = rng.uniform(-0.4, 0.4, (k, 3))
    face = rng.integers(3, size=k)
    box[np.arange(k), face] = np.sign(rng.normal(size=k)) * 0.4
    return np.vstack([floor, wall_a, wall_b, box + [0.5, 0.2, 0.4]])


def test_icp_2d_converges_from_a_small_offset():
    rng = np.random.default_rng(0)
    P = planar_structure(rng)
    T_gt = se2(4.0, -1.0, np.radians(30))
    Q = P @ T_gt[:2, :2].T + T_gt[:2, 3]
    T_init = se2(0.4, -0.3, np.radians(2.0)) @ T_gt  # 0.5 m, 2 deg off
    T = icp(
        P, Q, T_init, IcpConfig(enabled=True, max_correspondence_distance=1.5, iterations=50), 2
    )
    assert translation_error(T, T_gt) < 1e-3 and rotation_error_deg(T, T_gt) < 0.01
    assert translation_error(T_init, T_gt) > 0.4


def test_icp_2d_noisy_resampled_target():
    rng = np.random.default_rng(1)
    P = planar_structure(rng)
    Q = planar_structure(rng)  # a different sampling of the same world
    P, Q = P + rng.normal(0, 0.05, P.shape), Q + rng.normal(0, 0.05, Q.shape)
    T_gt = np.eye(4)
    T = icp(
        P,
        Q,
        se2(0.3, 0.2, np.radians(1.0)),
        IcpConfig(enabled=True, max_correspondence_distance=1.0, iterations=50),
        2,
    )
    assert translation_error(T, T_gt) < 0.15 and rotation_error_deg(T, T_gt) < 0.3


def test_icp_2d_leaves_z_untouched_and_accepts_3_columns():
    rng = np.random.default_rng(2)
    P = planar_structure(rng)
    T_init = se2(0.2, 0.1, 0.01)
    T_init[2, 3] = 5.0
    P3 = np.hstack([P, np.full((len(P), 1), 7.0)])
    T = icp(P3, P3, T_init, IcpConfig(max_correspondence_distance=1.0), 2)
    np.testing.assert_array_equal(T[2], T_init[2])
    np.testing.assert_array_equal(T[:2, 2], [0.0, 0.0])
    T_gt = np.eye(4)
    T_gt[2, 3] = 5.0  # identical clouds: ICP must undo the planar offset only
    assert translation_error(T, T_gt) < 1e-3 and rotation_error_deg(T, T_gt) < 0.01


def test_icp_3d_converges_from_a_small_offset():
    rng = np.random.default_rng(3)
    P = box_room(rng)
    T_gt = from_rt(rotation_about_axis([0.2, 0.3, 1.0], 0.7), [0.3, -0.2, 0.1])
    Q = P @ T_gt[:3, :3].T + T_gt[:3, 3]
    dT = from_rt(rotation_about_axis([1.0, -0.5, 0.2], np.radians(1.5)), [0.02, -0.02, 0.01])
    T = icp(
        P, Q, dT @ T_gt, IcpConfig(enabled=True, max_correspondence_distance=0.07, iterations=60), 3
    )
    assert translation_error(T, T_gt) < 2e-3 and rotation_error_deg(T, T_gt) < 0.05


@pytest.mark.parametrize("dim", [2, 3])
def test_icp_without_pairs_in_range_returns_the_initial_pose(dim):
    rng = np.random.default_rng(4)
    P = rng.uniform(-1, 1, (50, dim))
    T_init = np.eye(4)
    T_init[:dim, 3] = 100.0  # nothing within reach
    T = icp(P, P, T_init, IcpConfig(max_correspondence_distance=0.1), dim)
    np.testing.assert_allclose(T, T_init)
    np.testing.assert_allclose(icp(P[:2], P[:2], np.eye(4), IcpConfig(), dim), np.eye(4))


def test_icp_bad_input():
    P = np.zeros((10, 3))
    with pytest.raises(DiregInputError, match="T_init"):
        icp(P, P, np.eye(3), IcpConfig(), 3)
    with pytest.raises(DiregInputError, match="src_pts"):
        icp(np.zeros((10, 2)), P, np.eye(4), IcpConfig(), 3)
    with pytest.raises(DiregInputError, match="max_correspondence_distance"):
        icp(P, P, np.eye(4), IcpConfig(max_correspondence_distance=0.0), 3)
    with pytest.raises(DiregInputError, match="dim"):
        icp(P, P, np.eye(4), IcpConfig(), 4)
