"""Model selection without ground truth: the unsupervised feature-match recall on held-out pairs.

For every validation pair the model under test registers it through the ``Registrar`` (the same
code the teacher and the nodes use); the unsupervised inlier ratio is the fraction of its feature
correspondences within tau_1 under that *estimated* pose (``Registration.inlier_ratio``, the
paper's). FMR is the fraction of pairs whose ratio exceeds ``cfg.eval.fmr_inlier_ratio`` -- the
threshold ``evaluation.metrics.summarize`` applies to the GT inlier ratio, applied here to the
unsupervised one. ``T_gt`` is never read.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from direg_core.config import DiregConfig
from direg_core.training.data import PairData


@dataclass
class ValidationResult:
    """Unsupervised validation scores of one model on the validation pairs."""

    fmr: float
    mean_inlier_ratio: float
    num_pairs: int
    num_failed: int
    runtime_s: float

    def selection_key(self) -> tuple[float, float]:
        """Higher is better: FMR first, mean inlier ratio to break ties (RR and FMR
        saturate early, the inlier ratio keeps separating models)."""
        return (self.fmr, self.mean_inlier_ratio)

    def as_record(self) -> dict[str, Any]:
        return {
            "val_fmr": self.fmr,
            "val_inlier_ratio": self.mean_inlier_ratio,
            "val_pairs": self.num_pairs,
            "val_failed": self.num_failed,
            "val_time_s": self.runtime_s,
        }


def unsupervised_fmr(inlier_ratios: np.ndarray, min_ratio: float) -> float:
    """Fraction of pairs whose inlier ratio exceeds ``min_ratio`` (NaN for no pairs)."""
    r = np.asarray(inlier_ratios, np.float64)
    return float(np.mean(r > min_ratio)) if len(r) else float("nan")


def validate(
    registrar: Any, data: PairData, cfg: DiregConfig, batch_size: int = 8
) -> ValidationResult:
    """Register the first ``cfg.train.val_pairs`` pairs of ``data`` (0: all) and score them.

    ``registrar`` is a ``Registrar`` holding the model to judge; it is put in eval mode by the
    caller. Registrations that fail (too few voxels) count with inlier ratio 0.
    """
    t0 = time.perf_counter()
    n = len(data) if cfg.train.val_pairs <= 0 else min(cfg.train.val_pairs, len(data))
    ratios, failed = [], 0
    for start in range(0, n, batch_size):
        idx = range(start, min(n, start + batch_size))
        regs = registrar.register_many(
            [data.pairs[i] for i in idx], voxels=[data.teacher_voxels(i) for i in idx]
        )
        for r in regs:
            failed += int(not r.ok)
            ratios.append(r.inlier_ratio if r.source_voxels is not None else 0.0)
    ratios_a = np.asarray(ratios)
    return ValidationResult(
        fmr=unsupervised_fmr(ratios_a, cfg.eval.fmr_inlier_ratio),
        mean_inlier_ratio=float(ratios_a.mean()) if n else float("nan"),
        num_pairs=n,
        num_failed=failed,
        runtime_s=time.perf_counter() - t0,
    )
