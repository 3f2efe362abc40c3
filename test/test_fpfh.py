"""FPFH features and the classical FPFH + RANSAC baseline, in 3-D and 2-D."""

from __future__ import annotations

import time

import numpy as np
import pytest

from direg_core.config import IcpConfig, RansacConfig
from direg_core.errors import DiregInputError
from direg_core.evaluation.baselines import (
    _planar_normals,
    fpfh_features,
    fpfh_register,
    prior_only,
)
from direg_core.evaluation.metrics import inlier_ratio
from direg_core.transforms import (
    apply,
    from_rt,
    invert,
    rotation_about_axis,
    rotation_error_deg,
    se2,
    translation_error,
)


def box_surface(rng, center, size, density):
    pts = []
    for ax in range(3):
        o = [a for a in range(3) if a != ax]
        n = int(size[o[0]] * size[o[1]] * density)
        for sign in (-1, 1):
            p = np.empty((n, 3))
            p[:, ax] = center[ax] + sign * size[ax] / 2
            for a in o:
                p[:, a] = center[a] + rng.uniform(-size[a] / 2, size[a] / 2, n)
            pts.append(p)
    return np.vstack(pts)


def room(rng, density=150.0):
    """A 4 m x 4 m corner of a room: floor, two walls, four boxes (points per m^2: density)."""

    def plane(n, fill):
        return fill(int(n * density))

    floor = plane(16, lambda n: np.c_[rng.uniform(-2, 2, (n, 2)), np.zeros(n)])
    wall_a = plane(
        10, lambda n: np.c_[rng.uniform(-2, 2, n), np.full(n, 2.0), rng.uniform(0, 2.5, n)]
    )
    wall_b = plane(
        10, lambda n: np.c_[np.full(n, -2.0), rng.uniform(-2, 2, n), rng.uniform(0, 2.5, n)]
    )
    boxes = [
        box_surface(rng, c, s, density)
        for c, s in [
            ([0.5, 0.3, 0.4], [0.8, 0.6, 0.8]),
            ([-1, 1, 0.25], [0.5, 0.5, 0.5]),
            ([1.2, -1.0, 0.6], [0.4, 1.0, 1.2]),
            ([-0.8, -1.1, 0.15], [1.0, 0.4, 0.3]),
        ]
    ]
    return np.vstack([floor, wall_a, wall_b] + boxes)


def road(rng):
    """A radar-like planar world (metres): guardrails, side streets, poles."""

    def seg(a, b, n):
        u = rng.random((n, 1))
        return np.asarray(a) * (1 - u) + np.asarray(b) * u

    parts = [
        seg([-40, -6], [40, -6], 400),
        seg([-40, 7], [-5, 7], 200),
        seg([-5, 7], [-5, 15], 60),
        seg([5, 7], [40, 7], 200),
        seg([5, 7], [5, 12], 40),
        seg([12, 7], [18, 14], 60),
        seg([-25, -6], [-25, -14], 60),
        seg([20, -6], [28, -12], 60),
    ]
    parts += [
        np.asarray(c) + rng.normal(0, 0.2, (8, 2))
        for c in [(-30, 3), (-12, -3), (0, 4), (15, 2), (30, -2), (-20, 10), (25, 10)]
    ]
    return np.vstack(parts)


def scan_pair_3d(rng):
    """Two independent samplings of the room seen from two sensor poses, in their own frames."""
    T_w_s = from_rt(
        rotation_about_axis([0, 0, 1], 0.3) @ rotation_about_axis([1, 0, 0], 0.1), [0.2, -0.3, 1.0]
    )
    T_w_t = from_rt(rotation_about_axis([0, 0, 1], -1.5), [-0.3, 0.2, 1.2])
    src, tgt = room(rng), room(rng)
    src = apply(invert(T_w_s), src + rng.normal(0, 0.005, src.shape))
    tgt = apply(invert(T_w_t), tgt + rng.normal(0, 0.005, tgt.shape))
    return src, tgt, invert(T_w_t) @ T_w_s


def scan_pair_2d(rng, yaw):
    T_w_s = se2(-3.0, 0.5, 0.05)
    T_w_t = se2(3.0, -0.5, yaw)
    src = apply(invert(T_w_s), road(rng))
    tgt = apply(invert(T_w_t), road(rng))
    src += rng.normal(0, 0.05, src.shape)
    tgt += rng.normal(0, 0.05, tgt.shape)
    return src, tgt, invert(T_w_t) @ T_w_s


RANSAC_3D = RansacConfig(iterations=10000)


def test_fpfh_features_shape_and_content():
    rng = np.random.default_rng(0)
    for dim, pts, vs in [(3, room(rng, 60.0), 0.1), (2, road(rng), 0.5)]:
        f = fpfh_features(pts, vs, dim)
        assert f.shape == (len(pts), 33) and f.dtype == np.float32 and np.all(np.isfinite(f))
        assert np.unique(f.round(3), axis=0).shape[0] > len(pts) // 10  # not a constant descriptor


def test_planar_normals_lie_in_the_plane_and_face_the_viewpoint():
    rng = np.random.default_rng(1)
    xy = np.c_[rng.uniform(-10, 10, 200), np.full(200, 5.0)]  # a wall along x at y = 5
    n = _planar_normals(xy, 1.5, np.zeros(3))
    np.testing.assert_allclose(n[:, 2], 0.0)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    np.testing.assert_allclose(
        n[:, :2], np.tile([0.0, -1.0], (200, 1)), atol=1e-9
    )  # towards origin


def test_2d_fpfh_is_rotation_invariant():
    # Rotating the cloud about the viewpoint must not change the descriptor (normals are oriented
    # towards it, so their signs turn with the cloud).
    rng = np.random.default_rng(2)
    pts = road(rng)
    R = se2(0, 0, 2.0)
    f0 = fpfh_features(pts, 0.5, 2)
    f1 = fpfh_features(apply(R, pts), 0.5, 2)
    assert np.median(np.abs(f0 - f1).sum(1)) < 1e-3


def test_fpfh_ransac_registers_a_3d_room():
    src, tgt, T_gt = scan_pair_3d(np.random.default_rng(3))
    res = fpfh_register(src, tgt, 3, 0.1, RANSAC_3D, IcpConfig(enabled=False))
    assert res.ok
    assert translation_error(res.T, T_gt) < 0.05 and rotation_error_deg(res.T, T_gt) < 1.0
    # ICP (FCGF's 3DMatch setting, scaled to this 10 cm voxel) tightens it further.
    res_icp = fpfh_register(
        src, tgt, 3, 0.1, RANSAC_3D, IcpConfig(enabled=True, max_correspondence_distance=0.1)
    )
    assert translation_error(res_icp.T, T_gt) < 0.02 and rotation_error_deg(res_icp.T, T_gt) < 0.5


@pytest.mark.parametrize("yaw", [0.3, 2.5])
def test_fpfh_ransac_registers_a_2d_road(yaw):
    src, tgt, T_gt = scan_pair_2d(np.random.default_rng(4), yaw)
    res, src_c, tgt_c = fpfh_register(
        src, tgt, 2, 0.5, RansacConfig(), IcpConfig(), return_correspondences=True
    )
    assert res.ok
    # The radar success thresholds (the defaults): 0.5 m, 1 deg.
    assert translation_error(res.T, T_gt) < 0.5 and rotation_error_deg(res.T, T_gt) < 1.0
    assert src_c.shape == tgt_c.shape and src_c.shape[1] == 2
    assert res.inliers.shape == (len(src_c),)
    assert inlier_ratio(src_c, tgt_c, T_gt, 1.0) > 0.03


def test_fpfh_register_with_prior_returns_the_full_pose():
    src, tgt, T_gt = scan_pair_2d(np.random.default_rng(5), 0.4)
    T_prior = se2(2.0, -1.5, np.radians(10)) @ T_gt  # a GNSS-grade guess
    res, src_c, tgt_c = fpfh_register(
        src, tgt, 2, 0.5, RansacConfig(), IcpConfig(), T_prior=T_prior, return_correspondences=True
    )
    assert translation_error(res.T, T_gt) < 0.5 and rotation_error_deg(res.T, T_gt) < 1.0
    # The correspondence points are in the prior frame: the correction maps them.
    T_corr = res.T @ invert(T_prior)
    assert inlier_ratio(src_c, tgt_c, T_corr, 1.0) == pytest.approx(res.inlier_ratio)
    # The stage times, as the Registrar reports them, for the latency bench; the pose is the same.
    split: dict[str, float] = {}
    t0 = time.perf_counter()
    timed = fpfh_register(
        src, tgt, 2, 0.5, RansacConfig(), IcpConfig(), T_prior=T_prior, timings=split
    )
    wall = time.perf_counter() - t0
    assert set(split) == {"network", "matching", "solver"} and min(split.values()) > 0
    assert sum(split.values()) <= wall
    np.testing.assert_array_equal(timed.T, res.T)
    # The position prior measures the correction at the source sensor (the prior's translation):
    # a guess 2.5 m off keeps the pose; without a guess it is off, whatever sigma says.
    soft = fpfh_register(
        src, tgt, 2, 0.5, RansacConfig(prior_sigma_m=4.0), IcpConfig(), T_prior=T_prior
    )
    assert translation_error(soft.T, T_gt) < 0.5 and rotation_error_deg(soft.T, T_gt) < 1.0
    no_guess = fpfh_register(src, tgt, 2, 0.5, RansacConfig(prior_sigma_m=0.01), IcpConfig())
    np.testing.assert_array_equal(
        no_guess.T, fpfh_register(src, tgt, 2, 0.5, RansacConfig(), IcpConfig()).T
    )


def test_fpfh_register_degenerate_and_bad_input():
    T_prior = se2(1.0, 2.0, 0.1)
    res = fpfh_register(
        np.zeros((2, 2)), np.zeros((50, 2)), 2, 0.5, RansacConfig(), IcpConfig(), T_prior=T_prior
    )
    assert not res.ok and np.array_equal(res.T, T_prior)
    res = fpfh_register(np.ones((50, 3)), np.ones((50, 3)), 3, 0.1, RansacConfig(), IcpConfig())
    assert not res.ok
    with pytest.raises(DiregInputError, match="voxel_size"):
        fpfh_register(np.zeros((5, 2)), np.zeros((5, 2)), 2, 0.0, RansacConfig(), IcpConfig())
    with pytest.raises(DiregInputError, match="target_pts"):
        fpfh_register(np.zeros((5, 3)), np.zeros((5, 2)), 3, 0.1, RansacConfig(), IcpConfig())
    with pytest.raises(DiregInputError, match="points"):
        fpfh_features(np.zeros((0, 3)), 0.1, 3)


def test_prior_only():
    T = se2(1.0, 2.0, 0.3)
    res = prior_only(T)
    np.testing.assert_array_equal(res.T, T)
    assert res.T is not T and res.num_inliers == 0 and res.inliers.shape == (0,)
    with pytest.raises(DiregInputError, match="T_prior"):
        prior_only(np.eye(3))
