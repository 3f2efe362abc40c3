"""FCGF's hardest-contrastive loss, as ``HardestContrastiveLossTrainer`` in FCGF's lib/trainer.py
computes it (and DiReg's copy of it), plus an optional spatial exclusion of negatives.

Over a batch (features of all source clouds concatenated in ``F0``, of all target clouds in
``F1``, positives offset accordingly, as FCGF's collate does):

1. sample ``num_pos`` positive pairs and ``num_hn`` hard-negative candidates per side (uniformly,
   without replacement);
2. ``D01`` = L2 feature distances from the sampled positives' source features to the target
   candidates (``sqrt(d^2 + 1e-7)``, FCGF's ``pdist``), ``D10`` likewise the other way;
3. the hardest negative of each anchor is the nearest candidate; FCGF then *drops the anchor* when
   that nearest candidate forms a true positive pair (index pairs hashed and looked up among all
   positives) -- it does not search for the next nearest;
4. ``pos = mean relu(||f0 - f1||^2 - m_pos)`` (squared distance, hinge not squared),
   ``neg = (mean relu(m_neg - D01min)^2 + mean relu(m_neg - D10min)^2) / 2``, loss = pos + neg.

Optionally (DiReg's trainer has no such term) given negative pairs, up to ``num_pos`` of them
sampled, add ``w * rival``, ``rival = mean relu(m_neg - ||f0 - f1||)^2`` over them
(``train.rival_negatives``, ``w = train.rival_weight``).

The option FCGF lacks: with ``exclusion_radius > 0`` candidates of the same
cloud closer than that to the positive's matched point are removed *before* the minimum, so on a
dense guardrail the hardest negative is not the positive's own neighbour. Distances are measured
in each cloud's own frame, so any rigid frame of the coordinates gives the same result.

Computation differs from FCGF's only where the result cannot: the nearest candidate is found
without grad on ``|a|^2 + |b|^2 - 2ab`` (a matrix product, not FCGF's broadcast (P, H, C)
difference, which on CPU would allocate gigabytes per step), and its distance is then recomputed
with grad for the chosen pairs only -- the gradient of a minimum reaches its arg-min alone, so
value and gradient are FCGF's while the backward pass skips the (P, H) matrix.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree
from torch import Tensor


@dataclass
class LossOutput:
    """The loss and its parts; counts say how many terms each mean ran over."""

    loss: Tensor
    pos_loss: Tensor
    neg_loss: Tensor
    num_pos: int
    num_neg0: int
    num_neg1: int
    rival_loss: Tensor | None = None
    num_rival: int = 0


@dataclass
class NegativeExclusion:
    """Where every voxel of ``F0`` / ``F1`` lies, for the spatial exclusion of negatives.

    ``points*`` (N, D) coordinates in each cloud's own frame, ``cloud*`` (N,) the cloud (batch
    item) every row belongs to, ``radius`` in the units of the points (0 disables).
    """

    points0: np.ndarray
    points1: np.ndarray
    cloud0: np.ndarray
    cloud1: np.ndarray
    radius: float


def feature_distances(a: Tensor, b: Tensor) -> Tensor:
    """Row-wise L2 distances ``sqrt(||a_k - b_k||^2 + 1e-7)`` (FCGF's ``pdist(..., 'L2')``)."""
    return torch.sqrt((a - b).pow(2).sum(1) + 1e-7)


def pair_keys(i: np.ndarray, j: np.ndarray, n: int) -> np.ndarray:
    """One integer per index pair (FCGF's ``_hash`` with seed ``n = max(N0, N1)``)."""
    return np.asarray(i, np.int64) + np.asarray(j, np.int64) * n


def _excluded(
    anchor_rows: np.ndarray,
    cand_rows: np.ndarray,
    points: np.ndarray,
    cloud: np.ndarray,
    radius: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(anchor k, candidate h) index pairs with candidate h in the cloud of anchor k's matched
    point, closer than ``radius`` to it. A KD-tree keeps this O(P k) instead of a (P, H) matrix."""
    pts = np.asarray(points, np.float64)
    # Shift every cloud far along x so that points of different clouds are never neighbours.
    span = float(np.ptp(pts[:, 0])) + 2 * radius + 1.0
    shifted = pts.copy()
    shifted[:, 0] += np.asarray(cloud, np.float64) * span
    rec = cKDTree(shifted[anchor_rows]).sparse_distance_matrix(
        cKDTree(shifted[cand_rows]), radius, output_type="ndarray"
    )
    keep = rec["v"] < radius  # the tree includes the boundary, the exclusion is strict
    return rec["i"][keep].astype(np.int64), rec["j"][keep].astype(np.int64)


@torch.no_grad()
def _hardest(
    anchors: Tensor, cands: Tensor, excluded: tuple[np.ndarray, np.ndarray] | None
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest allowed candidate of every anchor: (column per row, rows that have one).

    Only the arg-min is needed here: the minimum's gradient reaches its arg-min alone, so the
    distance is recomputed with grad for the chosen pairs (P rows) instead of back-propagating
    through the whole (P, H) matrix. ``|b|^2 - 2ab`` orders every row as the distance does
    (``|a|^2`` is constant along a row).
    """
    d2 = torch.addmm((cands * cands).sum(1)[None, :], anchors, cands.T, alpha=-2.0)
    if excluded is not None:
        rows, cols = (torch.from_numpy(x).to(d2.device) for x in excluded)
        d2[rows, cols] = float("inf")
    dmin, dind = d2.min(1)
    return dind.cpu().numpy(), torch.isfinite(dmin).cpu().numpy()


def _mean_or_zero(x: Tensor, like: Tensor) -> Tensor:
    # An empty mean is NaN in FCGF; a batch with no term contributes nothing instead.
    return x.mean() if x.numel() else like.sum() * 0.0


def hardest_contrastive_loss(
    F0: Tensor,
    F1: Tensor,
    positives: np.ndarray,
    rng: np.random.Generator,
    num_pos: int = 1024,
    num_hn: int = 256,
    pos_margin: float = 0.1,
    neg_margin: float = 1.4,
    exclusion: NegativeExclusion | None = None,
    negatives: np.ndarray | None = None,
    rival_weight: float = 1.0,
) -> LossOutput:
    """FCGF's ``contrastive_hardest_negative_loss`` (pos + neg, neg weight 1).

    ``F0`` (N0, C) / ``F1`` (N1, C) features, ``positives`` (P, 2) int64 rows of (F0 row, F1 row),
    ``rng`` drives all sampling (so a resumed run draws the same samples). ``negatives`` (M, 2)
    rows like ``positives``: explicit negative pairs, their hinge added to the loss times
    ``rival_weight`` (None: none, and no draw from ``rng`` for them).
    """
    N0, N1 = len(F0), len(F1)
    positives = np.asarray(positives, np.int64).reshape(-1, 2)
    if len(positives) == 0:
        zero = (F0.sum() + F1.sum()) * 0.0
        return LossOutput(zero, zero, zero, 0, 0, 0)
    sel0 = rng.choice(N0, min(N0, num_hn), replace=False)
    sel1 = rng.choice(N1, min(N1, num_hn), replace=False)
    sampled = (
        positives[rng.choice(len(positives), num_pos, replace=False)]
        if len(positives) > num_pos
        else positives
    )
    pos0, pos1 = sampled[:, 0], sampled[:, 1]
    dev = F0.device

    def rows(a: np.ndarray) -> Tensor:
        return torch.from_numpy(a).to(dev)

    posF0, posF1 = F0[rows(pos0)], F1[rows(pos1)]

    ex01 = ex10 = None
    if exclusion is not None and exclusion.radius > 0:
        ex01 = _excluded(pos1, sel1, exclusion.points1, exclusion.cloud1, exclusion.radius)
        ex10 = _excluded(pos0, sel0, exclusion.points0, exclusion.cloud0, exclusion.radius)
    subF0, subF1 = F0[rows(sel0)], F1[rows(sel1)]
    D01ind, has01 = _hardest(posF0, subF1, ex01)
    D10ind, has10 = _hardest(posF1, subF0, ex10)
    D01min = feature_distances(posF0, subF1[rows(D01ind)])
    D10min = feature_distances(posF1, subF0[rows(D10ind)])

    seed = max(N0, N1)
    pos_keys = pair_keys(positives[:, 0], positives[:, 1], seed)
    mask0 = has01 & ~np.isin(pair_keys(pos0, sel1[D01ind], seed), pos_keys)
    mask1 = has10 & ~np.isin(pair_keys(sel0[D10ind], pos1, seed), pos_keys)

    pos_loss = F.relu((posF0 - posF1).pow(2).sum(1) - pos_margin).mean()
    neg0 = F.relu(neg_margin - D01min[rows(mask0)]).pow(2)
    neg1 = F.relu(neg_margin - D10min[rows(mask1)]).pow(2)
    neg_loss = (_mean_or_zero(neg0, F0) + _mean_or_zero(neg1, F1)) / 2
    loss = pos_loss + neg_loss
    rival_loss, num_rival = None, 0
    if negatives is not None:
        negatives = np.asarray(negatives, np.int64).reshape(-1, 2)
        if len(negatives) > num_pos:
            negatives = negatives[rng.choice(len(negatives), num_pos, replace=False)]
        d = feature_distances(F0[rows(negatives[:, 0])], F1[rows(negatives[:, 1])])
        rival_loss, num_rival = _mean_or_zero(F.relu(neg_margin - d).pow(2), F0), len(negatives)
        loss = loss + rival_weight * rival_loss
    return LossOutput(
        loss,
        pos_loss,
        neg_loss,
        len(sampled),
        int(mask0.sum()),
        int(mask1.sum()),
        rival_loss,
        num_rival,
    )
