"""Pseudo-labels: positives within tau_2, the many-to-many cap, exactness after augmentation."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from direg_core.cloud import Scan, ScanPair
from direg_core.config import DiregConfig
from direg_core.training.data import PairData
from direg_core.training.pseudo_labels import (
    PoseLabel,
    gate_label,
    ground_truth_rivals,
    labels_from_state,
    labels_to_state,
    map_pose_from_augmented,
    map_pose_to_augmented,
    positive_pairs,
    prefer_agreeing_views,
    registration_labels,
    rival_negatives,
)
from direg_core.transforms import apply, from_rt, invert, rotation_about_axis, se2


def _brute_force(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, r: float) -> set[tuple[int, int]]:
    d = np.linalg.norm(apply(T, src)[:, None, :] - tgt[None, :, :], axis=2)
    return {(int(i), int(j)) for i, j in zip(*np.nonzero(d < r))}


def test_positive_pairs_equal_brute_force() -> None:
    rng = np.random.default_rng(0)
    src, tgt = rng.uniform(0, 10, (300, 2)), rng.uniform(0, 10, (280, 2))
    T = se2(0.5, -0.3, 0.2)
    pairs = positive_pairs(src, tgt, T, 0.7)
    assert {tuple(p) for p in pairs.tolist()} == _brute_force(src, tgt, T, 0.7)
    assert pairs.dtype == np.int64 and len(pairs) > 100
    assert np.all(np.diff(pairs[:, 0]) >= 0)  # sorted


def test_cap_bounds_every_voxel_and_keeps_a_subset() -> None:
    # A dense "guardrail": many-to-many without the cap.
    x = np.linspace(0, 20, 200)
    src = np.stack([x, np.zeros_like(x)], 1)
    tgt = src + [0.03, 0.0]
    full = positive_pairs(src, tgt, np.eye(4), 1.0)
    capped = positive_pairs(src, tgt, np.eye(4), 1.0, max_per_voxel=3)
    assert np.bincount(full[:, 0]).max() > 10
    assert np.bincount(capped[:, 0]).max() <= 3 and np.bincount(capped[:, 1]).max() <= 3
    assert {tuple(p) for p in capped.tolist()} <= {tuple(p) for p in full.tolist()}
    # Every source voxel keeps its exact partner (the nearest on both sides).
    assert {(i, i) for i in range(200)} <= {tuple(p) for p in capped.tolist()}


def _pair(dim: int, seed: int = 0) -> tuple[ScanPair, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = 400
    world = rng.uniform(-15, 15, (n, 3))
    if dim == 2:
        world[:, 2] = 0.0
        T_gt = se2(1.5, -0.7, 0.3)
    else:
        T_gt = from_rt(
            rotation_about_axis(np.array([0.3, -0.2, 1.0]), 0.4), np.array([1.0, 0.5, -0.2])
        )
    # target = world; source = the same world seen from another pose, different subset + noise.
    tgt_idx, src_idx = rng.permutation(n)[:300], rng.permutation(n)[:300]
    src_pts = apply(invert(T_gt), world[src_idx]) + rng.normal(0, 0.02, (300, 3)) * (
        [1, 1, 0] if dim == 2 else 1
    )
    feats = rng.uniform(0, 20, (n, 1)).astype(np.float32)
    src = Scan(points=src_pts, features=feats[src_idx], feature_names=("rcs",))
    tgt = Scan(points=world[tgt_idx], features=feats[tgt_idx], feature_names=("rcs",))
    return ScanPair(src, tgt, np.eye(4), T_gt), T_gt


@pytest.mark.parametrize("dim", [2, 3])
def test_labels_under_true_pose_are_exact_after_augmentation(dim: int) -> None:
    cfg = DiregConfig()
    cfg.voxel.dim, cfg.voxel.voxel_size = dim, 0.5
    pair, T_gt = _pair(dim)
    data = PairData([pair], cfg)
    tau2 = cfg.train.positive_threshold_voxels * cfg.voxel.voxel_size
    for k in range(3):
        sp = data.student_pair(0, np.random.default_rng(k))
        assert not np.allclose(sp.T_aug_source, np.eye(4))
        pos = positive_pairs(sp.source_orig, sp.target_orig, T_gt, tau2)
        # The true transform between the student's augmented frames.
        T_aug = map_pose_to_augmented(T_gt, sp.T_aug_source, sp.T_aug_target)
        moved = apply(T_aug, sp.source.points)
        d = np.linalg.norm(moved[pos[:, 0]] - sp.target.points[pos[:, 1]], axis=1)
        assert len(pos) > 50 and np.all(d < tau2 + 1e-9)
        # ... and the set is exactly the GT positives of the augmented voxels.
        assert {tuple(p) for p in pos.tolist()} == _brute_force(
            sp.source.points, sp.target.points, T_aug, tau2
        )
        # Original coordinates are the kept input points of the augmented voxels.
        np.testing.assert_allclose(
            apply(sp.T_aug_source, sp.source_orig), sp.source.points, atol=1e-9
        )


def test_pose_maps_between_frames_are_inverse() -> None:
    Ts, Tt, T = se2(3, 1, 0.5), se2(-2, 4, -1.2), se2(0.3, 0.1, 0.05)
    np.testing.assert_allclose(
        map_pose_from_augmented(map_pose_to_augmented(T, Ts, Tt), Ts, Tt), T, atol=1e-12
    )


def test_gate_and_state_roundtrip() -> None:
    lab = PoseLabel(se2(1, 2, 0.3), 0.2)
    assert gate_label(lab, 0.0).usable and gate_label(lab, 0.1).usable
    gated = gate_label(lab, 0.5)
    assert not gated.usable and "0.5" in gated.reason
    back = labels_from_state(labels_to_state([lab, gated]))
    np.testing.assert_array_equal(back[0].T_target_from_source, lab.T_target_from_source)
    assert [b.usable for b in back] == [True, False]


def test_cycle_gate() -> None:
    lab = PoseLabel(se2(1, 2, 0.3), 0.2, cycle_error_m=0.8, cycle_error_deg=1.5)
    assert gate_label(lab, 0.0, 0.0, 0.0).usable  # both limits off
    assert gate_label(lab, 0.0, 1.0, 2.0).usable
    too_far = gate_label(lab, 0.0, 0.5, 2.0)
    assert not too_far.usable and "0.80 m" in too_far.reason and "deg" not in too_far.reason
    assert not gate_label(lab, 0.0, 1.0, 1.0).usable  # the angle alone fails it
    both = gate_label(lab, 0.5, 0.5, 1.0)
    assert both.reason.count(";") == 2  # ratio, metres and degrees all named
    unchecked = PoseLabel(se2(0, 0, 0), 0.2)  # the cycle was never computed
    assert gate_label(unchecked, 0.0).usable and not gate_label(unchecked, 0.0, 1.0).usable
    assert gate_label(gate_label(lab, 0.0, 0.5), 0.0).usable is False  # unusable stays unusable


def test_ambiguity_gate() -> None:
    lab = PoseLabel(se2(1, 2, 0.3), 0.2, ambiguity=0.7)
    assert gate_label(lab, 0.0).usable  # off by default
    assert gate_label(lab, 0.0, max_ambiguity=0.8).usable
    rival = gate_label(lab, 0.0, max_ambiguity=0.7)  # at the limit: refused
    assert not rival.usable and "ambiguity 0.70" in rival.reason
    unknown = PoseLabel(se2(0, 0, 0), 0.2)  # a solver that cannot tell (3-D), or never asked
    assert (
        gate_label(unknown, 0.0).usable and not gate_label(unknown, 0.0, max_ambiguity=0.8).usable
    )
    skipped = PoseLabel(se2(0, 0, 0), 0.2, ambiguity=0.9)  # the teacher skipped its cycle check
    both = gate_label(skipped, 0.0, 1.0, 2.0, max_ambiguity=0.8)
    assert not both.usable and "forward-backward" not in both.reason and "ambiguity" in both.reason


def test_labels_the_teachers_views_disagree_on_are_second_choices() -> None:
    from direg_core.registration import failed_registration

    lab = PoseLabel(se2(1, 2, 0.3), 0.2, views_disagreeing=2)
    assert not prefer_agreeing_views(lab, 1).preferred and prefer_agreeing_views(lab, 1).usable
    assert prefer_agreeing_views(lab, 2).preferred
    assert prefer_agreeing_views(PoseLabel(se2(1, 2, 0.3), 0.2), 0).preferred  # one view
    reg = replace(failed_registration(np.eye(4), "x"), ok=True, views_disagreeing=1)
    assert registration_labels([reg])[0].views_disagreeing == 1


def test_rival_negatives_pair_each_post_with_its_neighbour() -> None:
    x = np.arange(0.0, 40.0, 4.0)
    posts = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)  # a row of posts, 4 m apart
    T, T_rival = se2(0.0, 0.0, 0.0), se2(4.0, 0.0, 0.0)  # the truth and a one-post slide
    neg = rival_negatives(posts, posts, T, [T_rival], radius=1.0, exclusion=1.0)
    np.testing.assert_array_equal(neg, np.stack([np.arange(9), np.arange(1, 10)], 1))
    # A rival that is the label's own pose (or within the exclusion of it) gives no negatives.
    assert len(rival_negatives(posts, posts, T, [se2(0.3, 0.0, 0.0)], 1.0, 1.0)) == 0
    assert len(rival_negatives(posts, posts, T, [], 1.0, 1.0)) == 0
    # Two rivals (one post and two posts along) pool their pairs, each pair once, sorted.
    both = rival_negatives(posts, posts, T, [T_rival, se2(-8.0, 0.0, 0.0), T_rival], 1.0, 1.0)
    expected = np.concatenate(
        [
            np.stack([np.arange(9), np.arange(1, 10)], 1),
            np.stack([np.arange(2, 10), np.arange(8)], 1),
        ]
    )
    np.testing.assert_array_equal(both, expected[np.lexsort((expected[:, 1], expected[:, 0]))])


def test_strong_supervised_negatives_are_the_wrong_poses_pairs_under_ground_truth() -> None:
    """Posts 4 m apart, seen from two places 1.5 m and 2 deg apart: RANSAC's chosen pose is a
    one-post slide, its rival the truth up to noise. Ground truth keeps the slide alone as a
    rival, and its negatives pair each post with its neighbour, none near a true partner."""
    rng = np.random.default_rng(0)
    x = np.arange(0.0, 60.0, 4.0)
    world = np.stack([x, rng.uniform(-0.2, 0.2, len(x)), np.zeros_like(x)], 1)
    T_src, T_tgt = se2(0.0, 0.0, 0.0), se2(1.5, 0.3, np.radians(2.0))
    src, tgt = apply(invert(T_src), world), apply(invert(T_tgt), world)
    T_gt = invert(T_tgt) @ T_src
    slide = T_gt @ se2(4.0, 0.0, 0.0)  # every post onto its neighbour
    near_truth = T_gt @ se2(0.2, 0.0, np.radians(0.5))  # within RANSAC's distinct test
    turned = T_gt @ se2(0.0, 0.0, np.radians(5.0))  # a wrong heading, no slide at the centre
    rivals = ground_truth_rivals(T_gt, src, [slide, near_truth, turned], 2.0, 3.0)
    assert len(rivals) == 2
    np.testing.assert_array_equal(rivals[0], slide)
    np.testing.assert_array_equal(rivals[1], turned)
    assert ground_truth_rivals(T_gt, src, [near_truth, T_gt], 2.0, 3.0) == ()
    neg = rival_negatives(src, tgt, T_gt, rivals[:1], radius=1.0, exclusion=1.0)
    np.testing.assert_array_equal(neg, np.stack([np.arange(14), np.arange(1, 15)], 1))
    # Against ground truth every negative is a different post (4 m), no true partner.
    gaps = np.linalg.norm(apply(T_gt, src[neg[:, 0]]) - tgt[neg[:, 1]], axis=1)
    assert np.all(gaps > 3.0)
