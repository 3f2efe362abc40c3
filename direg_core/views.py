"""``registrar.views``: which of a pair's turned views stand for it, and the pose kept.

Each view is one solve of the pair with the source turned about its sensor; the views' poses are
in one frame (``voxelize.rotated_source_views``). A slide along periodic structure seldom wins in
most views, so the pose most views agree on wins, and the inlier-weighted mean of it and the
views agreeing with it is kept (docs/DEPARTURES.md, "Rotated views").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from direg_core.config import RegistrarConfig
from direg_core.transforms import mean_pose, rotation_error_deg, translation_error


def agreed_views(
    poses: Sequence[np.ndarray], ok: Sequence[bool], inliers: Sequence[int], gate: RegistrarConfig
) -> list[int]:
    """The view whose pose most of the solved views agree with (within
    ``registrar.view_agreement_m`` / ``_deg``), then the one whose agreeing views hold the most
    ``inliers`` (each view's own count), followed by the others agreeing with it; [0] (the
    unturned source) when no view solved."""

    def agree(a: int, b: int) -> bool:
        return (
            ok[b]
            and translation_error(poses[a], poses[b]) < gate.view_agreement_m
            and rotation_error_deg(poses[a], poses[b]) < gate.view_agreement_deg
        )

    def support(v: int) -> tuple[int, int]:
        if not ok[v]:
            return (-1, 0)
        agreeing = [n for w, n in enumerate(inliers) if agree(v, w)]
        return len(agreeing), sum(agreeing)

    best = max(range(len(poses)), key=support)
    if not ok[best]:
        return [best]
    return [best] + [j for j in range(len(poses)) if j != best and agree(best, j)]


def kept_pose(poses: Sequence[np.ndarray], inliers: Sequence[int], agreed: list[int]) -> np.ndarray:
    """The inlier-weighted mean of the ``agreed`` views' poses: each view's pose carries its own
    matching noise, and the mean halved the near misses at 0.5-0.7 m (docs/RESULTS.md,
    2026-12-25, later)."""
    return mean_pose([poses[j] for j in agreed], [max(1, inliers[j]) for j in agreed])
