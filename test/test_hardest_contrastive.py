"""FCGF hardest-contrastive loss: a hand computation, the spatial exclusion, FCGF's reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from direg_core.training.hardest_contrastive import NegativeExclusion, hardest_contrastive_loss

F0 = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]])
F1 = torch.tensor([[0.8, 0.6], [0.0, 1.0], [-1.0, 0.0]])
POS = np.array([[0, 0], [1, 2]])


def _relu(x: float) -> float:
    return max(x, 0.0)


def _loss(exclusion: NegativeExclusion | None = None):
    # num_pos / num_hn above the sizes: every positive and every candidate is used.
    return hardest_contrastive_loss(
        F0,
        F1,
        POS,
        np.random.default_rng(0),
        num_pos=10,
        num_hn=10,
        pos_margin=0.1,
        neg_margin=1.4,
        exclusion=exclusion,
    )


def test_equals_hand_computation_without_exclusion() -> None:
    # Positives: ||f0_0 - f1_0||^2 = 0.04 + 0.36 = 0.4, ||f0_1 - f1_2||^2 = 2.
    pos = (_relu(0.4 - 0.1) + _relu(2.0 - 0.1)) / 2
    # D01: anchor f0_0's nearest F1 row is f1_0 -> (0, 0) is a positive -> FCGF drops the anchor.
    # anchor f0_1's nearest is f1_1 (distance sqrt(0 + 1e-7)) -> (1, 1) is no positive: kept.
    neg0 = _relu(1.4 - math.sqrt(1e-7)) ** 2
    # D10: anchor f1_0's nearest F0 row is f0_2 (sqrt(0.08)) -> (2, 0) no positive: kept;
    # anchor f1_2's nearest is f0_1 (sqrt 2) -> (1, 2) is a positive: dropped.
    neg1 = _relu(1.4 - math.sqrt(0.08 + 1e-7)) ** 2
    out = _loss()
    assert out.pos_loss.item() == pytest.approx(pos, rel=1e-6)
    assert out.neg_loss.item() == pytest.approx((neg0 + neg1) / 2, rel=1e-6)
    assert out.loss.item() == pytest.approx(pos + (neg0 + neg1) / 2, rel=1e-6)
    assert (out.num_pos, out.num_neg0, out.num_neg1) == (2, 1, 1)


def test_equals_hand_computation_with_spatial_exclusion() -> None:
    ex = NegativeExclusion(
        points0=np.array([[0.0, 0.0], [3.0, 0.0], [3.5, 0.0]]),
        points1=np.array([[0.0, 0.0], [0.5, 0.0], [5.0, 0.0]]),
        cloud0=np.zeros(3, int),
        cloud1=np.zeros(3, int),
        radius=1.0,
    )
    pos = (_relu(0.4 - 0.1) + _relu(2.0 - 0.1)) / 2
    # D01, anchor (0, 0): f1_0, f1_1 lie within 1 of target point 0 -> only f1_2 (distance 2)
    # remains, (0, 2) no positive, hinge relu(1.4 - 2) = 0. Anchor (1, 2): only f1_2 itself is
    # excluded, the nearest is f1_1 as before.
    neg0 = (0.0 + _relu(1.4 - math.sqrt(1e-7)) ** 2) / 2
    # D10, anchor (0, 0): f0_0 excluded, nearest f0_2 (sqrt 0.08) kept. Anchor (1, 2): f0_1 and
    # f0_2 (0.5 from source point 1) excluded, f0_0 at distance 2 remains: hinge 0.
    neg1 = (_relu(1.4 - math.sqrt(0.08 + 1e-7)) ** 2 + 0.0) / 2
    out = _loss(ex)
    assert out.pos_loss.item() == pytest.approx(pos, rel=1e-6)
    assert out.neg_loss.item() == pytest.approx((neg0 + neg1) / 2, rel=1e-6)
    assert (out.num_neg0, out.num_neg1) == (2, 2)


def test_exclusion_is_per_cloud_and_fully_excluded_anchors_drop() -> None:
    pts = np.zeros((3, 2))
    everything = NegativeExclusion(pts, pts, np.zeros(3, int), np.zeros(3, int), radius=10.0)
    out = _loss(everything)
    assert (out.num_neg0, out.num_neg1) == (0, 0) and out.neg_loss.item() == 0.0
    # Same coordinates, but every row its own cloud: only the matched row itself is excluded,
    # exactly as with one cloud whose points lie far apart.
    own = NegativeExclusion(pts, pts, np.arange(3), np.arange(3), radius=10.0)
    far = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]])
    apart = NegativeExclusion(far, far, np.zeros(3, int), np.zeros(3, int), radius=10.0)
    assert _loss(own).neg_loss.item() == pytest.approx(_loss(apart).neg_loss.item())
    assert _loss(own).neg_loss.item() != pytest.approx(_loss().neg_loss.item())


def _fcgf_reference(F0, F1, positives, rng, num_pos, num_hn, pos_thresh=0.1, neg_thresh=1.4):
    """FCGF lib/trainer.py contrastive_hardest_negative_loss, transcribed (broadcast pdist)."""
    N0, N1 = len(F0), len(F1)
    hash_seed = max(N0, N1)
    sel0 = rng.choice(N0, min(N0, num_hn), replace=False)
    sel1 = rng.choice(N1, min(N1, num_hn), replace=False)
    if len(positives) > num_pos:
        sample = positives[rng.choice(len(positives), num_pos, replace=False)]
    else:
        sample = positives
    posF0, posF1 = F0[sample[:, 0]], F1[sample[:, 1]]
    D01 = torch.sqrt(((posF0[:, None] - F1[sel1][None]) ** 2).sum(2) + 1e-7)
    D10 = torch.sqrt(((posF1[:, None] - F0[sel0][None]) ** 2).sum(2) + 1e-7)
    D01min, D01ind = D01.min(1)
    D10min, D10ind = D10.min(1)
    h = lambda a, b: a + b * hash_seed  # noqa: E731 (FCGF's _hash)
    pos_keys = h(positives[:, 0], positives[:, 1])
    mask0 = ~np.isin(h(sample[:, 0], sel1[D01ind.numpy()]), pos_keys)
    mask1 = ~np.isin(h(sel0[D10ind.numpy()], sample[:, 1]), pos_keys)
    pos_loss = F.relu((posF0 - posF1).pow(2).sum(1) - pos_thresh)
    n0 = F.relu(neg_thresh - D01min[torch.from_numpy(mask0)]).pow(2)
    n1 = F.relu(neg_thresh - D10min[torch.from_numpy(mask1)]).pow(2)
    return pos_loss.mean(), (n0.mean() + n1.mean()) / 2


def test_matches_fcgf_reference_with_sampling_and_gradients() -> None:
    g = torch.Generator().manual_seed(0)
    A = F.normalize(torch.randn(300, 32, generator=g), dim=1).requires_grad_()
    B = F.normalize(torch.randn(280, 32, generator=g), dim=1).requires_grad_()
    rng = np.random.default_rng(1)
    positives = np.stack([rng.integers(0, 300, 900), rng.integers(0, 280, 900)], 1)
    out = hardest_contrastive_loss(
        A, B, positives, np.random.default_rng(7), num_pos=256, num_hn=64
    )
    ref_pos, ref_neg = _fcgf_reference(A, B, positives, np.random.default_rng(7), 256, 64)
    torch.testing.assert_close(out.pos_loss, ref_pos)
    torch.testing.assert_close(out.neg_loss, ref_neg, rtol=1e-5, atol=1e-6)
    assert out.num_pos == 256
    (ga,) = torch.autograd.grad(out.loss, A, retain_graph=True)
    (gr,) = torch.autograd.grad(ref_pos + ref_neg, A)
    torch.testing.assert_close(ga, gr, rtol=1e-4, atol=1e-6)


def test_no_positives_gives_a_zero_loss_that_backpropagates() -> None:
    A = torch.randn(5, 4, requires_grad=True)
    out = hardest_contrastive_loss(A, A, np.zeros((0, 2), np.int64), np.random.default_rng(0))
    out.loss.backward()
    assert out.loss.item() == 0.0 and out.num_pos == 0


def test_rival_negatives_add_their_hinge_and_leave_the_rest_unchanged() -> None:
    plain = _loss()
    # (0, 1): ||f0_0 - f1_1|| = sqrt 2 > 1.4 -> 0; (2, 0): sqrt(0.08) -> (1.4 - sqrt 0.08)^2.
    neg = np.array([[0, 1], [2, 0]])
    out = hardest_contrastive_loss(
        F0,
        F1,
        POS,
        np.random.default_rng(0),
        num_pos=10,
        num_hn=10,
        pos_margin=0.1,
        neg_margin=1.4,
        negatives=neg,
    )
    rival = (0.0 + _relu(1.4 - math.sqrt(0.08 + 1e-7)) ** 2) / 2
    assert out.rival_loss.item() == pytest.approx(rival, rel=1e-6) and out.num_rival == 2
    assert (
        out.pos_loss.item() == plain.pos_loss.item()
        and out.neg_loss.item() == plain.neg_loss.item()
    )
    assert out.loss.item() == pytest.approx(plain.loss.item() + rival, rel=1e-6)
    heavy = hardest_contrastive_loss(
        F0,
        F1,
        POS,
        np.random.default_rng(0),
        num_pos=10,
        num_hn=10,
        pos_margin=0.1,
        neg_margin=1.4,
        negatives=neg,
        rival_weight=3.0,
    )
    assert heavy.rival_loss.item() == pytest.approx(rival, rel=1e-6)  # reported unweighted
    assert heavy.loss.item() == pytest.approx(plain.loss.item() + 3 * rival, rel=1e-6)
    assert plain.rival_loss is None and plain.num_rival == 0
    none = hardest_contrastive_loss(
        F0,
        F1,
        POS,
        np.random.default_rng(0),
        num_pos=10,
        num_hn=10,
        negatives=np.zeros((0, 2), np.int64),
    )
    assert none.rival_loss.item() == 0.0 and none.loss.item() == pytest.approx(plain.loss.item())
