"""RANSAC (2-D SE(2) and 3-D open3d), rigid fit and the solve() dispatcher."""

from __future__ import annotations

import numpy as np
import pytest
from ransac_support import correspondences, random_pose

from direg_core.config import DiregConfig, RansacConfig
from direg_core.config_checks import validate
from direg_core.errors import ConfigError, DiregInputError
from direg_core.solvers import SolverResult, ransac_2d, ransac_3d, rigid_fit, solve
from direg_core.transforms import (
    is_rigid,
    rotation_error_deg,
    se2,
    translation_error,
)

# Radar scale in 2-D (50 m, tau = 2 voxels of 0.5 m), 3DMatch scale in 3-D (2 m, tau = 0.1 m).
CASES = {
    2: dict(K=500, extent=50.0, noise=0.05, tau=1.0, cfg=RansacConfig(iterations=5000)),
    3: dict(K=1000, extent=2.0, noise=0.01, tau=0.1, cfg=RansacConfig(iterations=10000)),
}


@pytest.mark.parametrize("dim", [2, 3])
def test_recovers_random_transforms_with_80_percent_outliers(dim):
    c = CASES[dim]
    rng = np.random.default_rng(10 + dim)
    for _ in range(4):
        P, Q, T, inl = correspondences(rng, dim, c["K"], 0.8, c["extent"], c["noise"])
        res = solve(P, Q, dim, c["tau"], c["cfg"])
        assert isinstance(res, SolverResult) and res.ok
        assert is_rigid(res.T)
        assert translation_error(res.T, T) < 0.05
        assert rotation_error_deg(res.T, T) < 0.5
        # The mask marks (nearly) the true inliers and the ratio is consistent with it.
        assert res.inliers.shape == (c["K"],) and res.inliers.dtype == bool
        assert res.num_inliers == int(res.inliers.sum())
        assert res.inlier_ratio == pytest.approx(res.num_inliers / c["K"])
        assert (res.inliers & inl).sum() >= 0.95 * inl.sum()
        assert (res.inliers & ~inl).sum() <= 0.02 * c["K"]


def test_ransac_2d_planar_pose_is_embedded_and_z_ignored():
    rng = np.random.default_rng(3)
    P, Q, T, _ = correspondences(rng, 2, 300, 0.5, 50.0, 0.02)
    P3 = np.hstack([P, rng.normal(size=(300, 1))])  # Scan points carry a z column; it is ignored
    res = ransac_2d(P3, np.hstack([Q, np.zeros((300, 1))]), 1.0, RansacConfig())
    assert translation_error(res.T, T) < 0.05
    assert np.allclose(res.T[2], [0, 0, 1, 0]) and np.allclose(res.T[:2, 2], 0)


@pytest.mark.parametrize("dim", [2, 3])
def test_far_from_origin_coordinates_keep_accuracy(dim):
    # Map-frame coordinates (1e5 m offsets): the float32 scoring works on centred points.
    c = CASES[dim]
    rng = np.random.default_rng(7)
    T = random_pose(rng, dim)
    T[:dim, 3] += 1e5
    P, Q, T, _ = correspondences(rng, dim, c["K"], 0.6, c["extent"], c["noise"], T=T)
    P = P + 1e5
    Q = P @ T[:dim, :dim].T + T[:dim, 3] + rng.normal(0, c["noise"], P.shape)
    res = solve(P, Q, dim, c["tau"], c["cfg"])
    # Compare where the points land (RTE itself is dominated by the 1e5 m lever arm of any tiny
    # rotation error): the alignment error on the cloud must stay at the noise level.
    moved, moved_gt = (P @ A[:dim, :dim].T + A[:dim, 3] for A in (res.T, T))
    assert np.max(np.linalg.norm(moved - moved_gt, axis=1)) < 0.05
    assert rotation_error_deg(res.T, T) < 0.5 and res.inlier_ratio > 0.99


@pytest.mark.parametrize("dim", [2, 3])
def test_same_seed_same_result(dim):
    c = CASES[dim]
    P, Q, _, _ = correspondences(np.random.default_rng(5), dim, c["K"], 0.85, c["extent"], 0.2)
    a = solve(P, Q, dim, c["tau"], c["cfg"])
    b = solve(P, Q, dim, c["tau"], c["cfg"])
    np.testing.assert_array_equal(a.T, b.T)
    np.testing.assert_array_equal(a.inliers, b.inliers)
    assert a.iterations == b.iterations


def test_2d_seed_changes_sampling():
    P, Q, _, _ = correspondences(np.random.default_rng(5), 2, 400, 0.9, 50.0, 0.3)
    Ts = {
        solve(P, Q, 2, 1.0, RansacConfig(iterations=50, refine=False, seed=s)).T.tobytes()
        for s in range(5)
    }
    assert len(Ts) > 1  # the seed really drives the sampling


def test_refinement_improves_noisy_pose():
    # a 2-point hypothesis carries its two points' noise; the least-squares
    # refit on all inliers is what makes sub-degree rotation errors reachable.
    rng = np.random.default_rng(11)
    errs = {True: [], False: []}
    for _ in range(5):
        P, Q, T, _ = correspondences(rng, 2, 500, 0.7, 20.0, 0.3)
        for refine in (True, False):
            res = ransac_2d(P, Q, 1.0, RansacConfig(refine=refine, iterations=300))
            errs[refine].append(rotation_error_deg(res.T, T))
    assert np.mean(errs[True]) < np.mean(errs[False])
    assert max(errs[True]) < 0.5


@pytest.mark.parametrize("dim", [2, 3])
def test_staged_refinement_drops_the_band_of_near_matches(dim):
    # A correspondence that lands on the true partner's neighbour voxel is within tau_1 of the
    # true pose but off by ~a voxel; when such near matches lean one way (here +0.8 m in x) the
    # tau_1 refit is dragged by them and a refit at tau_1 / 2 is not.
    rng = np.random.default_rng(5)
    T = se2(1.0, -2.0, np.radians(4.0)) if dim == 2 else random_pose(rng, 3)
    P = rng.uniform(-30, 30, (400, dim))
    Q = P @ T[:dim, :dim].T + T[:dim, 3] + rng.normal(0, 0.03, (400, dim))
    Q[:120, 0] += 0.8  # near matches, inside tau_1 = 1 m
    Q[300:] = rng.uniform(-30, 30, (100, dim))  # gross outliers
    one = solve(P, Q, dim, 1.0, RansacConfig(iterations=2000, refine_thresholds=[1.0]))
    staged = solve(P, Q, dim, 1.0, RansacConfig(iterations=2000, refine_thresholds=[1.0, 0.5]))
    assert translation_error(one.T, T) > 0.15
    assert translation_error(staged.T, T) < 0.05
    # the inlier mask and ratio stay defined at tau_1: the near matches still count
    assert staged.inliers[:120].mean() > 0.9 and staged.inliers[300:].mean() < 0.1
    assert staged.inlier_ratio == pytest.approx(staged.inliers.mean())


def test_large_correspondence_sets_are_scored_preemptively_and_still_recovered():
    # top-k matching hands RANSAC k x voxels candidates; above PREEMPT_SUBSET every hypothesis is
    # scored on a subset first. It must still find the pose among 90 % outliers, repeatably.
    from direg_core.solvers import ransac2d

    rng = np.random.default_rng(21)
    K = 6 * ransac2d.PREEMPT_SUBSET
    P, Q, T, inl = correspondences(rng, 2, K, 0.9, 50.0, 0.05)
    res = ransac_2d(P, Q, 1.0, RansacConfig())
    assert translation_error(res.T, T) < 0.05 and rotation_error_deg(res.T, T) < 0.1
    assert (res.inliers & inl).sum() >= 0.95 * inl.sum()
    assert ransac_2d(P, Q, 1.0, RansacConfig()).T.tobytes() == res.T.tobytes()


def test_refine_thresholds_are_checked():
    cfg = DiregConfig()
    cfg.ransac.refine_thresholds = [1.0, 0.0]
    with pytest.raises(ConfigError, match="refine_thresholds"):
        validate(cfg)
    cfg.ransac.refine_thresholds = [1.0]
    cfg.matching.top_k = 0
    with pytest.raises(ConfigError, match="matching.top_k"):
        validate(cfg)
    cfg.matching.top_k = 12
    cfg.train.teacher_top_k = 0
    with pytest.raises(ConfigError, match="train.teacher_top_k"):
        validate(cfg)
    cfg.train.teacher_top_k, cfg.train.teacher_refine_thresholds = 1, [1.5]
    with pytest.raises(ConfigError, match="train.teacher_refine_thresholds"):
        validate(cfg)


def test_2d_sample_checks_reject_short_and_inconsistent_pairs():
    # Every pair of source points is closer than min_sample_distance -> no valid sample, no crash.
    rng = np.random.default_rng(0)
    P = rng.uniform(0, 0.3, (50, 2))
    res = ransac_2d(P, P + 1.0, 0.1, RansacConfig(min_sample_distance=1.0))
    assert not res.ok and "min_sample_distance" in res.reason
    assert np.array_equal(res.T, np.eye(4)) and res.num_inliers == 0 and res.inliers.shape == (50,)
    # Segment lengths that differ by more than 2 tau everywhere (target scaled x3) -> no sample.
    P = rng.uniform(-20, 20, (50, 2))
    res = ransac_2d(P, 3.0 * P, 0.5, RansacConfig())
    assert not res.ok


@pytest.mark.parametrize("dim,K", [(2, 0), (2, 1), (3, 0), (3, 2)])
def test_too_few_correspondences_is_a_failed_result(dim, K):
    P = np.arange(K * dim, dtype=float).reshape(K, dim)
    res = solve(P, P, dim, 0.5, RansacConfig())
    assert not res.ok and "at least" in res.reason
    assert np.array_equal(res.T, np.eye(4)) and res.inliers.shape == (K,)


@pytest.mark.parametrize("dim", [2, 3])
def test_identical_points_are_a_failed_result(dim):
    P = np.ones((100, dim))
    res = solve(P, np.zeros((100, dim)), dim, 0.5, RansacConfig())
    assert not res.ok and "coincide" in res.reason
    Q = np.random.default_rng(0).normal(size=(100, dim))
    assert not solve(Q, P, dim, 0.5, RansacConfig()).ok


def test_3d_all_outliers_does_not_crash():
    rng = np.random.default_rng(2)
    res = ransac_3d(
        rng.uniform(-1, 1, (200, 3)),
        rng.uniform(-1, 1, (200, 3)),
        0.01,
        RansacConfig(iterations=2000),
    )
    assert is_rigid(res.T) and res.inliers.shape == (200,)


@pytest.mark.parametrize(
    "bad,match",
    [
        (dict(src=np.zeros((5, 4))), "src"),
        (dict(tgt=np.zeros((6, 2))), "row-aligned"),
        (dict(src=np.full((5, 2), np.nan)), "NaN"),
        (dict(threshold=0.0), "threshold"),
        (dict(threshold=-1.0), "threshold"),
        (dict(dim=4), "dim"),
    ],
)
def test_malformed_input_raises_naming_the_parameter(bad, match):
    args = dict(src=np.zeros((5, 2)), tgt=np.zeros((5, 2)), dim=2, threshold=1.0)
    args.update(bad)
    with pytest.raises(DiregInputError, match=match):
        solve(args["src"], args["tgt"], args["dim"], args["threshold"], RansacConfig())


# ---- rigid_fit ---------------------------------------------------------------------------------


@pytest.mark.parametrize("dim", [2, 3])
def test_rigid_fit_exact_on_noise_free_data(dim):
    rng = np.random.default_rng(dim)
    for _ in range(5):
        T = random_pose(rng, dim)
        P = rng.normal(size=(20, dim)) * 5
        Q = P @ T[:dim, :dim].T + T[:dim, 3]
        np.testing.assert_allclose(rigid_fit(P, Q), T, atol=1e-9)


@pytest.mark.parametrize("dim", [2, 3])
def test_rigid_fit_minimal_sets(dim):
    rng = np.random.default_rng(4)
    T = random_pose(rng, dim)
    P = rng.normal(size=(dim, dim)) * 3  # 2 points in 2-D, 3 in 3-D
    np.testing.assert_allclose(rigid_fit(P, P @ T[:dim, :dim].T + T[:dim, 3]), T, atol=1e-9)


def test_rigid_fit_weights_ignore_zero_weight_outliers():
    rng = np.random.default_rng(1)
    T = random_pose(rng, 3)
    P = rng.normal(size=(30, 3))
    Q = P @ T[:3, :3].T + T[:3, 3]
    Q[:10] += rng.normal(size=(10, 3)) * 5
    w = np.r_[np.zeros(10), np.full(20, 2.5)]
    np.testing.assert_allclose(rigid_fit(P, Q, w), T, atol=1e-9)


def test_rigid_fit_never_returns_a_reflection():
    rng = np.random.default_rng(2)
    P = rng.normal(size=(30, 3))
    Q = P * np.array([1.0, 1.0, -1.0])  # a mirror image: plain SVD would give det -1
    T = rigid_fit(P, Q)
    assert is_rigid(T) and np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    P2 = rng.normal(size=(30, 2))
    T2 = rigid_fit(P2, P2 * np.array([1.0, -1.0]))
    assert np.linalg.det(T2[:2, :2]) == pytest.approx(1.0)


def test_rigid_fit_bad_input():
    with pytest.raises(DiregInputError, match="src"):
        rigid_fit(np.zeros((4, 5)), np.zeros((4, 5)))
    with pytest.raises(DiregInputError, match="same rows"):
        rigid_fit(np.zeros((4, 2)), np.zeros((3, 2)))
    with pytest.raises(DiregInputError, match="at least 2"):
        rigid_fit(np.zeros((1, 3)), np.zeros((1, 3)))
    with pytest.raises(DiregInputError, match="weights"):
        rigid_fit(np.zeros((3, 3)), np.zeros((3, 3)), weights=[1, -1, 1])
