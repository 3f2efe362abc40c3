"""The 2-D solver's priors: the GNSS prior gate, the ambiguity of aliased (periodic) scenes and
their rival poses, and the position prior against slides."""

from __future__ import annotations

import numpy as np
import pytest
from ransac_support import correspondences

from direg_core.config import RansacConfig
from direg_core.solvers import ransac_2d, ransac_3d
from direg_core.transforms import rotation_error_deg, se2, translation_error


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
