"""RANSAC (2-D SE(2) and 3-D open3d), rigid fit and the solve() dispatcher."""

from __future__ import annotations

import numpy as np
import pytest

from direg_core.config import DiregConfig, RansacConfig
from direg_core.config_checks import validate
from direg_core.errors import ConfigError, DiregInputError
from direg_core.solvers import SolverResult, ransac_2d, ransac_3d, rigid_fit, solve
from direg_core.transforms import (
    from_rt,
    is_rigid,
    rotation_about_axis,
    rotation_error_deg,
    se2,
    translation_error,
)


def random_pose(rng: np.random.Generator, dim: int) -> np.ndarray:
    if dim == 2:
        return se2(*rng.uniform(-10, 10, 2), rng.uniform(-np.pi, np.pi))
    return from_rt(
        rotation_about_axis(rng.normal(size=3), rng.uniform(0, np.pi)), rng.uniform(-1, 1, 3)
    )


def correspondences(rng, dim, K, outlier_fraction, extent, noise, T=None):
    """K putative matches, a fraction replaced by uniform outliers: (P, Q, T, inlier mask)."""
    T = random_pose(rng, dim) if T is None else T
    P = rng.uniform(-extent, extent, (K, dim))
    Q = P @ T[:dim, :dim].T + T[:dim, 3] + rng.normal(0, noise, (K, dim))
    out = rng.random(K) < outlier_fraction
    Q[out] = rng.uniform(-1.2 * extent, 1.2 * extent, (int(out.sum()), dim)) + T[:dim, 3]
    return P, Q, T, ~out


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


def test_2d_prior_gate_prefers_the_true_pose_over_a_larger_aliased_consensus():
    """A 40-point group agrees on a pose 8 m / 20 deg off the prior, 25 true matches sit near it:
    the global search takes the aliased group, a gate at the prior's uncertainty takes the truth."""
    rng = np.random.default_rng(3)
    T_true, T_alias = se2(0.3, -0.2, np.radians(1.0)), se2(8.0, 0.0, np.radians(20.0))
    P = rng.uniform(-40, 40, (140, 2))
    Q = rng.uniform(-48, 48, (140, 2))
    Q[:25] = P[:25] @ T_true[:2, :2].T + T_true[:2, 3]
    Q[25:65] = P[25:65] @ T_alias[:2, :2].T + T_alias[:2, 3]
    free = ransac_2d(P, Q, 1.0, RansacConfig(iterations=5000))
    assert translation_error(free.T, T_alias) < 0.1
    gated = ransac_2d(
        P, Q, 1.0, RansacConfig(iterations=5000, max_correction_m=2.0, max_correction_deg=5.0)
    )
    assert gated.ok and translation_error(gated.T, T_true) < 0.1
    assert rotation_error_deg(gated.T, T_true) < 0.1


def test_2d_gate_that_excludes_every_hypothesis_fails_cleanly_naming_the_option():
    rng = np.random.default_rng(4)
    T = se2(20.0, 0.0, 0.0)
    P = rng.uniform(-30, 30, (60, 2))
    res = ransac_2d(P, P + T[:2, 3], 1.0, RansacConfig(iterations=500, max_correction_m=1.0))
    assert not res.ok and "max_correction_m" in res.reason


def _posts(rng: np.random.Generator, period: float = 4.0) -> np.ndarray:
    """Guardrail posts every ``period`` m on both sides of a 60 m road: exactly periodic."""
    x = np.arange(-30.0, 30.0 + 1e-9, period)
    return np.concatenate(
        [np.stack([x, np.full_like(x, -7.0)], 1), np.stack([x, np.full_like(x, 7.0)], 1)]
    )


def test_2d_ambiguity_is_high_for_a_slide_along_periodic_posts_and_low_for_a_unique_pose():
    """Each post matched to itself and to the next post (descriptors that cannot tell posts
    apart): the true pose and the one-period slide explain as many matches, a rival pose. With
    only the true matches among outliers no other pose comes close."""
    rng = np.random.default_rng(5)
    T = se2(0.4, -0.3, np.radians(2.0))
    posts = _posts(rng)
    moved = posts @ T[:2, :2].T + T[:2, 3]
    nxt = np.roll(moved, -1, axis=0)  # the neighbouring post one period along the road
    P = np.concatenate([posts, posts])
    Q = np.concatenate([moved, nxt])
    aliased = ransac_2d(P, Q, 1.0, RansacConfig(iterations=5000))
    assert aliased.ok and aliased.ambiguity > 0.8
    # The rival is the other explanation, one post spacing (4 m) along the road from the chosen one.
    assert len(aliased.T_rivals) == 1  # ransac.num_rivals, default 1
    assert abs(translation_error(aliased.T_rivals[0], aliased.T) - 4.0) < 0.5
    # A rival must be another pose: with distinct_m beyond the period the slide is the same one.
    same_mode = ransac_2d(
        P, Q, 1.0, RansacConfig(iterations=5000, distinct_m=10.0, distinct_deg=30.0)
    )
    assert same_mode.ambiguity < aliased.ambiguity
    Pu = rng.uniform(-30, 30, (200, 2))
    Qu = Pu @ T[:2, :2].T + T[:2, 3]
    out = rng.random(200) < 0.6
    Qu[out] = rng.uniform(-36, 36, (int(out.sum()), 2))
    unique = ransac_2d(Pu, Qu, 1.0, RansacConfig(iterations=5000))
    assert unique.ok and translation_error(unique.T, T) < 0.1
    assert 0.0 <= unique.ambiguity < 0.3
    exact = ransac_2d(Pu, Pu @ T[:2, :2].T + T[:2, 3], 1.0, RansacConfig(iterations=500))
    assert exact.ambiguity == 0.0 and exact.T_rivals == ()  # every sample gives the one pose


def test_2d_reports_several_rivals_each_a_different_slide():
    """Each post matched to itself and to the next two posts: three slides explain as many
    matches. ``num_rivals`` 2 reports the two that are not the chosen pose, not the first rival
    twice; the ambiguity is the first rival's, whatever the count."""
    rng = np.random.default_rng(5)
    T = se2(0.4, -0.3, np.radians(2.0))
    posts = _posts(rng)
    moved = posts @ T[:2, :2].T + T[:2, 3]
    P = np.concatenate([posts] * 3)
    Q = np.concatenate([moved, np.roll(moved, -1, axis=0), np.roll(moved, -2, axis=0)])
    slides = [T, se2(4.0, 0.0, 0.0) @ T, se2(8.0, 0.0, 0.0) @ T]  # the posts run along x
    two = ransac_2d(P, Q, 1.0, RansacConfig(iterations=5000, num_rivals=2))
    one = ransac_2d(P, Q, 1.0, RansacConfig(iterations=5000, num_rivals=1))
    poses = [two.T, *two.T_rivals]
    assert len(two.T_rivals) == 2
    assert all(min(translation_error(X, S) for S in slides) < 0.5 for X in poses)
    assert all(translation_error(a, b) > 3.5 for i, a in enumerate(poses) for b in poses[i + 1 :])
    assert two.ambiguity == one.ambiguity > 0.8
    np.testing.assert_allclose(one.T_rivals[0], two.T_rivals[0])
    none = ransac_2d(P, Q, 1.0, RansacConfig(iterations=5000, num_rivals=0))
    assert none.T_rivals == () and none.ambiguity == one.ambiguity


def test_ambiguity_is_reported_under_preemptive_scoring_and_unknown_in_3d():
    rng = np.random.default_rng(6)
    T = se2(1.0, 2.0, 0.1)
    P = rng.uniform(-30, 30, (2000, 2))
    Q = P @ T[:2, :2].T + T[:2, 3]
    out = rng.random(2000) < 0.7
    Q[out] = rng.uniform(-36, 36, (int(out.sum()), 2))
    res = ransac_2d(P, Q, 1.0, RansacConfig(iterations=2000))  # K > 512: preemptive scoring
    assert res.ok and 0.0 <= res.ambiguity < 0.3
    P3, Q3, _, _ = correspondences(rng, 3, 300, 0.5, 2.0, 0.005)
    res3 = ransac_3d(P3, Q3, 0.1, RansacConfig(iterations=1000))
    assert np.isnan(res3.ambiguity) and res3.T_rivals == ()


def _aliased_posts(
    rng: np.random.Generator, T: np.ndarray, K_noise: int
) -> tuple[np.ndarray, np.ndarray]:
    """Posts matched to themselves under ``T`` and, a few more of them, to the post two periods
    along (an 8 m slide with more support than the truth), plus ``K_noise`` outliers."""
    posts = _posts(rng)
    moved = posts @ T[:2, :2].T + T[:2, 3]
    slid = np.roll(moved, -2, axis=0)
    P = np.concatenate([posts, posts, posts[:6], rng.uniform(-30, 30, (K_noise, 2))])
    Q = np.concatenate([moved, slid, slid[:6], rng.uniform(-36, 36, (K_noise, 2))])
    return P, Q


@pytest.mark.parametrize("K_noise", [40, 1200])  # all scored, and preemptively (K > 512)
def test_2d_position_prior_prefers_the_pose_near_the_prior_over_a_larger_slide(K_noise):
    """The 8 m slide fits 6 more matches than the truth; the truth is where the prior put the
    source sensor (anchor) up to 1 m. Inliers alone take the slide, the soft prior the truth."""
    rng = np.random.default_rng(7)
    T = se2(0.8, -0.4, np.radians(1.0))
    P, Q = _aliased_posts(rng, T, K_noise)
    anchor = np.array([0.0, -7.0])  # the source sensor, in the prior frame
    free = ransac_2d(P, Q, 1.0, RansacConfig(iterations=5000, prior_sigma_m=0.0), anchor)
    assert translation_error(free.T, T) > 7.0  # prior_sigma_m 0: the paper's count
    soft = ransac_2d(P, Q, 1.0, RansacConfig(iterations=5000, prior_sigma_m=4.0), anchor)
    assert soft.ok and translation_error(soft.T, T) < 0.1 and rotation_error_deg(soft.T, T) < 0.1
    # the slide is still reported as the rival, and scores above the chosen pose on inliers
    assert any(abs(translation_error(R, soft.T) - 8.0) < 0.5 for R in soft.T_rivals)
    assert soft.ambiguity > 0.8
    # without an anchor there is nothing to measure the correction at: the option does nothing
    none = ransac_2d(P, Q, 1.0, RansacConfig(iterations=5000, prior_sigma_m=4.0))
    np.testing.assert_array_equal(none.T, free.T)


def test_2d_position_prior_does_not_penalise_a_rotation_about_the_sensor():
    """A prior with the heading wrong by 90 deg but the position right: the true pose rotates
    the cloud about the anchor, which it does not move, so it costs nothing and wins over a
    smaller-rotation pose that moves the sensor by 12 m, even with a tight sigma."""
    rng = np.random.default_rng(8)
    anchor = np.array([5.0, 3.0])
    R90 = se2(0.0, 0.0, np.radians(90.0))
    T_true = se2(*anchor, 0.0) @ R90 @ se2(*(-anchor), 0.0)  # rotation about the anchor
    T_far = se2(12.0, 0.0, 0.0)
    P = rng.uniform(-30, 30, (150, 2))
    Q = rng.uniform(-36, 36, (150, 2))
    Q[:40] = P[:40] @ T_true[:2, :2].T + T_true[:2, 3]
    Q[40:90] = P[40:90] @ T_far[:2, :2].T + T_far[:2, 3]  # 10 more matches
    res = ransac_2d(P, Q, 1.0, RansacConfig(iterations=5000, prior_sigma_m=2.0), anchor)
    assert translation_error(res.T, T_true) < 0.1 and rotation_error_deg(res.T, T_true) < 0.1
    assert translation_error(ransac_2d(P, Q, 1.0, RansacConfig(iterations=5000)).T, T_far) < 0.1
    # At sigma 1 m the 12 m pose costs 72 > its 50 inliers: no support, never a negative one.
    tight = ransac_2d(P, Q, 1.0, RansacConfig(iterations=5000, prior_sigma_m=1.0), anchor)
    assert translation_error(tight.T, T_true) < 0.1 and 0.0 <= tight.ambiguity < 0.2


def test_2d_position_prior_off_reproduces_the_plain_search_exactly():
    rng = np.random.default_rng(9)
    P, Q = _aliased_posts(rng, se2(0.3, 0.2, 0.05), 200)
    a = ransac_2d(P, Q, 1.0, RansacConfig(iterations=3000))
    b = ransac_2d(P, Q, 1.0, RansacConfig(iterations=3000, prior_sigma_m=0.0), np.array([1.0, 2.0]))
    np.testing.assert_array_equal(a.T, b.T)
    assert a.ambiguity == b.ambiguity and a.iterations == b.iterations
