"""Pseudo-labels: the positive voxel pairs of the student's clouds under a (pseudo-)pose.

A positive is a pair (i, j) of student voxels, source i and target j, with
``||T_hat p_src_orig(i) - p_tgt_orig(j)|| < tau_2``, ``tau_2 = positive_threshold_voxels *
voxel_size`` (the paper: 2 voxels, as SGP). The student's voxels are the *augmented* clouds
voxelised, but each voxel keeps the index of its input point (``Voxels.kept``), so its
original-frame coordinates are known exactly and ``T_hat`` (found by the teacher in the original
frames) never needs approximating in the augmented ones.

On dense lines (guardrails) "every pair within tau_2" is many-to-many; an
optional cap keeps, for every voxel on either side, only its ``max_per_voxel`` nearest partners.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from direg_core.config import DiregConfig
from direg_core.grid import unique_rows
from direg_core.transforms import apply, rotation_error_deg
from direg_core.voxelize import Voxels


@dataclass
class PoseLabel:
    """A pseudo-pose for one training pair, as the label source (teacher, FPFH, GT) gave it.

    ``T_target_from_source`` maps the source's original (sensor) frame into the target's;
    ``inlier_ratio`` is the source's own confidence (the teacher's unsupervised inlier ratio);
    ``usable`` false means the pair gets no positives this time, with ``reason`` saying why;
    ``cycle_error_m`` / ``_deg`` the teacher's forward-backward disagreement (NaN: not checked);
    ``ambiguity`` its RANSAC's rival-pose support (``SolverResult.ambiguity``; NaN: unknown) and
    ``T_rivals`` its rival poses in the same frames, best first (empty: none known).
    """

    T_target_from_source: np.ndarray
    inlier_ratio: float = 1.0
    usable: bool = True
    reason: str = ""
    cycle_error_m: float = float("nan")
    cycle_error_deg: float = float("nan")
    ambiguity: float = float("nan")
    T_rivals: tuple[np.ndarray, ...] = ()
    views_disagreeing: int = 0  # the teacher's views that disagree with the pose (teacher_views)
    # False: a second choice, trained only where the step's pool has too few first choices
    # (``prefer_agreeing_views``, ``labelling.first_usable``).
    preferred: bool = True


def gate_label(
    label: PoseLabel,
    min_inlier_ratio: float,
    max_cycle_m: float = 0.0,
    max_cycle_deg: float = 0.0,
    max_ambiguity: float = 0.0,
) -> PoseLabel:
    """Mark a label unusable when its inlier ratio is below ``min_inlier_ratio``, its
    forward-backward disagreement above ``max_cycle_m`` / ``max_cycle_deg`` or its ambiguity at
    or above ``max_ambiguity`` (0 disables each).

    A label whose cycle or ambiguity is unknown (NaN) fails that gate when it is enabled: the
    caller asked for the check, so a missing one must not pass silently.
    """
    if not label.usable:
        return label
    why = []
    if min_inlier_ratio > 0 and label.inlier_ratio < min_inlier_ratio:
        why.append(f"inlier ratio {label.inlier_ratio:.3f} < gate {min_inlier_ratio}")
    rival = max_ambiguity > 0 and not label.ambiguity < max_ambiguity  # NaN fails
    for value, limit, unit in (
        (label.cycle_error_m, max_cycle_m, "m"),
        (label.cycle_error_deg, max_cycle_deg, "deg"),
    ):
        # NaN fails, except where the teacher skipped the check because the pose has a rival
        if limit > 0 and not value <= limit and not (rival and math.isnan(value)):
            why.append(f"forward-backward disagreement {value:.2f} {unit} > gate {limit}")
    if rival:
        why.append(f"ambiguity {label.ambiguity:.2f} >= gate {max_ambiguity} (a rival pose)")
    if why:
        return replace(label, usable=False, reason="; ".join(why))
    return label


def prefer_agreeing_views(label: PoseLabel, max_disagreeing: int) -> PoseLabel:
    """``label`` as a second choice where more than ``max_disagreeing`` of the teacher's views
    disagree with it (none do with one view)."""
    if label.views_disagreeing <= max_disagreeing:
        return label
    return replace(label, preferred=False)


def gate_fitness(label: PoseLabel, fitness: float, min_fitness: float) -> PoseLabel:
    """SGP's verifier: mark a usable label unusable when its ``fitness`` (the overlap under it,
    ``labelling.sgp_fitness``) is below ``min_fitness`` (0 disables it)."""
    if not label.usable or min_fitness <= 0 or fitness >= min_fitness:
        return label
    return replace(label, usable=False, reason=f"fitness {fitness:.3f} < gate {min_fitness}")


def labels_to_state(labels: Sequence[PoseLabel]) -> dict[str, torch.Tensor]:
    """Labels as tensors (checkpointable with ``weights_only`` loading)."""
    return {
        "T": torch.from_numpy(np.stack([x.T_target_from_source for x in labels])),
        "inlier_ratio": torch.tensor([x.inlier_ratio for x in labels], dtype=torch.float64),
        "usable": torch.tensor([x.usable for x in labels]),
    }


def labels_from_state(state: dict[str, torch.Tensor]) -> list[PoseLabel]:
    """Inverse of :func:`labels_to_state` (reasons are not kept)."""
    return [
        PoseLabel(T.numpy().copy(), float(r), bool(u))
        for T, r, u in zip(state["T"], state["inlier_ratio"], state["usable"])
    ]


def _rank_within_groups(groups: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Rank (0 = nearest) of every record among the records of its group, by distance."""
    order = np.lexsort((dist, groups))
    g_sorted = groups[order]
    starts = np.r_[0, np.flatnonzero(np.diff(g_sorted)) + 1]
    first_of_group = np.repeat(starts, np.diff(np.r_[starts, len(order)]))
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order)) - first_of_group
    return rank


def positive_pairs(
    src_points: np.ndarray,
    tgt_points: np.ndarray,
    T_target_from_source: np.ndarray,
    radius: float,
    max_per_voxel: int = 0,
) -> np.ndarray:
    """(P, 2) int64 ``[i_src, j_tgt]`` with ``||T p_src(i) - p_tgt(j)|| < radius``, sorted.

    ``src_points`` (M, D), ``tgt_points`` (K, D), D = 2 or 3, in their own frames. With
    ``max_per_voxel > 0`` a pair is kept only if it is among the ``max_per_voxel`` nearest partners
    of both its source and its target voxel, so no voxel takes part in more positives than that.
    """
    if len(src_points) == 0 or len(tgt_points) == 0:
        return np.zeros((0, 2), np.int64)
    moved = apply(T_target_from_source, src_points)
    rec = cKDTree(moved).sparse_distance_matrix(cKDTree(tgt_points), radius, output_type="ndarray")
    i, j, d = rec["i"].astype(np.int64), rec["j"].astype(np.int64), rec["v"]
    # cKDTree includes the boundary (<= r); the definition is strict.
    keep = d < radius
    i, j, d = i[keep], j[keep], d[keep]
    if max_per_voxel > 0 and len(i):
        keep = (_rank_within_groups(i, d) < max_per_voxel) & (
            _rank_within_groups(j, d) < max_per_voxel
        )
        i, j = i[keep], j[keep]
    pairs = np.stack([i, j], axis=1)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def rival_negatives(
    src_points: np.ndarray,
    tgt_points: np.ndarray,
    T_target_from_source: np.ndarray,
    T_rivals: Sequence[np.ndarray],
    radius: float,
    exclusion: float,
) -> np.ndarray:
    """(M, 2) int64 ``[i_src, j_tgt]``: the pairs rival poses would make positives, as negatives.

    A slide along periodic posts pairs each post with its neighbour; under the label's pose those
    are different places that the descriptors must tell apart. The rivals' pairs are pooled
    (each pair once, sorted); pairs whose target point lies within ``exclusion`` of the source
    point under the label's pose are dropped (the positive's own neighbourhood, as the loss's
    negative exclusion).
    """
    found = [positive_pairs(src_points, tgt_points, T, radius) for T in T_rivals]
    pairs = unique_rows(np.concatenate(found))[0] if found else np.zeros((0, 2), np.int64)
    if len(pairs) == 0:
        return pairs
    moved = apply(T_target_from_source, src_points[pairs[:, 0]])
    far = np.linalg.norm(moved - tgt_points[pairs[:, 1]], axis=1) >= exclusion
    return pairs[far]


def ground_truth_rivals(
    T_gt: np.ndarray,
    source_points: np.ndarray,
    poses: Sequence[np.ndarray],
    distinct_m: float,
    distinct_deg: float,
) -> tuple[np.ndarray, ...]:
    """The poses among ``poses`` that ground truth shows to be wrong: the strong supervised
    mode's rivals.

    ``poses`` are what RANSAC on the model's own matches found (its chosen pose, then its rival
    poses); one that moves the source's centroid ``distinct_m`` or more away from where ``T_gt``
    puts it, or turns ``distinct_deg`` or more from it, is a confusion of the model (a slide
    along posts, a wrong heading) whose point pairs the descriptors must tell apart. The test is
    the one RANSAC uses to call two poses distinct (``ransac.distinct_*``).
    """
    c = np.asarray(source_points, float).mean(0, keepdims=True) if len(source_points) else None
    out = []
    for T in poses:
        far = c is not None and float(np.linalg.norm(apply(T, c) - apply(T_gt, c))) >= distinct_m
        if far or rotation_error_deg(T, T_gt) >= distinct_deg:
            out.append(T)
    return tuple(out)


def map_pose_to_augmented(
    T_target_from_source: np.ndarray, T_aug_src: np.ndarray, T_aug_tgt: np.ndarray
) -> np.ndarray:
    """The same pose between the augmented frames: ``T_aug_tgt @ T @ inv(T_aug_src)``."""
    return T_aug_tgt @ T_target_from_source @ np.linalg.inv(T_aug_src)


def map_pose_from_augmented(
    T_augt_from_augs: np.ndarray, T_aug_src: np.ndarray, T_aug_tgt: np.ndarray
) -> np.ndarray:
    """A pose found between augmented frames, back in the original frames (``teacher_aug``)."""
    return np.linalg.inv(T_aug_tgt) @ T_augt_from_augs @ T_aug_src


def registration_labels(regs: Sequence[Any]) -> list[PoseLabel]:
    """Labels from ``Registrar`` results (the teacher): its pose, its unsupervised inlier ratio."""
    return [
        PoseLabel(
            r.T_target_from_source,
            float(r.inlier_ratio),
            bool(r.ok),
            r.reason,
            float(r.cycle_error_m),
            float(r.cycle_error_deg),
            float(r.ambiguity),
            r.T_rivals_target_from_source,
            int(r.views_disagreeing),
        )
        for r in regs
    ]


def fpfh_label(
    T_prior: np.ndarray, source_voxels: Voxels, target_voxels: Voxels, cfg: DiregConfig
) -> PoseLabel:
    """SGP's bootstrap label: FPFH + the same RANSAC on the prior-frame voxels of one pair.

    Its confidence is the FPFH correspondences' inlier ratio under the RANSAC pose; SGP's
    verifier thresholds the overlap instead (``labelling.sgp_fitness``).
    """
    from direg_core.evaluation.baselines import fpfh_register  # late: pulls in open3d

    res = fpfh_register(
        source_voxels.points,
        target_voxels.points,
        cfg.voxel.dim,
        cfg.voxel.voxel_size,
        cfg.ransac,
        cfg.icp,
        top_k=cfg.matching.top_k,
    )
    return PoseLabel(res.T @ T_prior, float(res.inlier_ratio), bool(res.ok), res.reason)
