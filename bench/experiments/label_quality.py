"""How good are the teacher's pseudo-labels, and what does each label gate keep?

Registers training pairs of the default simulated world the way the trainer's teacher does
(un-augmented, source in the GNSS frame, global RANSAC) and scores the pseudo-poses against the
simulator's ground truth -- a diagnostic only: training never reads it. A label is *right* within
the RR thresholds (0.5 m, 1 deg), a *near miss* within 1.5 m / 3 deg, else *wrong*; the positive
precision is the fraction of its positives (pairs within tau_2 under the pseudo-pose) that are
within tau_2 under the true pose too. Then, for each gate (none, the inlier-ratio gate
``train.min_label_inlier_ratio``, the forward-backward gate ``train.label_max_cycle_m/_deg``,
the ambiguity gate ``train.label_max_ambiguity`` alone and with the forward-backward one, and
the teacher's views: with ``--set train.teacher_views=3``, the labels that at most 1 or none of the
views disagree with, ``train.label_max_disagreeing_views``), the fraction of labels it keeps and
their quality.

The config is ``--config`` (default: the built-in defaults; ``--config paper``: the paper's
settings) with ``--set`` overrides.

    python -m bench.experiments.label_quality [--pairs 200] [--threads 1] [--checkpoint CKPT ...]
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from bench.common import (
    add_config_arg,
    add_json_arg,
    add_set_arg,
    add_threads_arg,
    checkpoint_step,
    config_label,
    load_bench_config,
    sample_pairs,
    set_threads,
    write_json,
)
from direg_core.config import teacher_config
from direg_core.config_io import parse_overrides
from direg_core.evaluation.metrics import format_table, rre_deg, rte
from direg_core.io.pairs import mine_pairs
from direg_core.model import build_model
from direg_core.registrar import Registrar
from direg_core.sources import simulated_scans
from direg_core.training.checkpoint import load_model_for_inference
from direg_core.training.pseudo_labels import positive_pairs
from direg_core.transforms import apply, invert

# (name, min inlier ratio, max cycle m, max cycle deg, max ambiguity, max disagreeing views or
# -1 for off; with train.teacher_views 1 no view disagrees)
GATES = [
    ("none", 0.0, 0.0, 0.0, 0.0, -1),
    ("inlier ratio >= 0.05", 0.05, 0.0, 0.0, 0.0, -1),
    ("forward-backward 2 m / 3 deg", 0.0, 2.0, 3.0, 0.0, -1),
    ("forward-backward 1 m / 2 deg (the default)", 0.0, 1.0, 2.0, 0.0, -1),
    ("ambiguity < 0.8", 0.0, 0.0, 0.0, 0.8, -1),
    ("forward-backward 1 m / 2 deg + ambiguity < 0.8", 0.0, 1.0, 2.0, 0.8, -1),
    ("forward-backward 1 m / 2 deg + ambiguity < 0.7", 0.0, 1.0, 2.0, 0.7, -1),
    ("views agree", 0.0, 0.0, 0.0, 0.0, 0),
    ("forward-backward 1 m / 2 deg + at most 1 view disagrees", 0.0, 1.0, 2.0, 0.0, 1),
    ("forward-backward 1 m / 2 deg + views agree", 0.0, 1.0, 2.0, 0.0, 0),
]


def label_records(registrar: Registrar, pairs: list, batch: int, tau2: float) -> np.ndarray:
    """Per pair: (RTE, RRE, inlier ratio, cycle m, cycle deg, positive precision, ambiguity,
    views disagreeing)."""
    rows = []
    for s in tqdm(range(0, len(pairs), batch), desc="labels", leave=False):
        chunk = pairs[s : s + batch]
        for p, r in zip(chunk, registrar.register_many(chunk, check_cycle=True)):
            T = r.T_target_from_source
            prec = np.nan
            if r.source_voxels is not None:
                sv, tv = r.source_voxels.points, r.target_voxels.points
                pos = positive_pairs(sv, tv, r.T_correction, tau2)
                if len(pos):
                    T_gt_corr = p.T_gt @ invert(p.T_prior)
                    d = np.linalg.norm(apply(T_gt_corr, sv[pos[:, 0]]) - tv[pos[:, 1]], axis=1)
                    prec = float(np.mean(d < tau2))
            rows.append(
                (
                    rte(T, p.T_gt),
                    rre_deg(T, p.T_gt),
                    r.inlier_ratio,
                    r.cycle_error_m,
                    r.cycle_error_deg,
                    prec,
                    r.ambiguity,
                    r.views_disagreeing,
                )
            )
    return np.array(rows, float)


def gate_rows(
    model: str, a: np.ndarray, rte_thr: float, rre_thr: float, steps: int | None = None
) -> dict[str, dict]:
    right = (a[:, 0] < rte_thr) & (a[:, 1] < rre_thr)
    near = (a[:, 0] < 3 * rte_thr) & (a[:, 1] < 3 * rre_thr) & ~right
    out = {}
    for name, ratio, cyc_m, cyc_deg, amb, views in GATES:
        keep = np.ones(len(a), bool)
        if ratio > 0:
            keep &= a[:, 2] >= ratio
        if cyc_m > 0:
            keep &= (a[:, 3] <= cyc_m) & (a[:, 4] <= cyc_deg)
        if amb > 0:
            keep &= a[:, 6] < amb
        if views >= 0:
            keep &= a[:, 7] <= views
        k = max(int(keep.sum()), 1)
        row = {
            "kept (%)": 100 * keep.mean(),
            "right (%)": 100 * right[keep].sum() / k,
            "near miss (%)": 100 * near[keep].sum() / k,
            "wrong (%)": 100 * (keep & ~right & ~near).sum() / k,
            "positive precision (%)": 100 * np.nanmean(a[keep, 5]) if keep.any() else np.nan,
        }
        out[f"{model}, gate {name}"] = {
            **{key: round(float(v), 1) for key, v in row.items()},
            "n": int(keep.sum()),
            "steps": steps,
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--pairs", type=int, default=200, help="training pairs to label")
    add_threads_arg(ap)
    ap.add_argument(
        "--checkpoint", type=Path, nargs="*", default=[], help="trained teachers to score"
    )
    add_set_arg(
        ap,
        "override an option of --config, e.g. --set train.teacher_top_k=12;"
        " every teacher registers as the trainer's does (train.teacher_*)",
    )
    add_config_arg(ap)
    add_json_arg(ap, "label_quality")
    args = ap.parse_args()
    set_threads(args.threads)
    overrides = parse_overrides(args.set)
    cfg = teacher_config(load_bench_config(args.config, overrides))
    train = mine_pairs(simulated_scans(cfg), cfg.data.mining)["train"]
    pairs = sample_pairs(train, args.pairs, seed=1)
    torch.manual_seed(cfg.train.seed)
    models = {"untrained": (cfg, build_model(cfg).eval())}
    steps: dict[str, int | None] = {"untrained": 0}
    for ck in args.checkpoint:
        c, net = load_model_for_inference(ck)  # keyed by the path: run folders share names
        # the checkpoint's network and voxels, the teacher's matching, solver and views
        teach = replace(c, matching=cfg.matching, ransac=cfg.ransac, registrar=cfg.registrar)
        models[str(ck)] = (teach, net)
        steps[str(ck)] = checkpoint_step(ck)
    rows: dict[str, dict] = {}
    for name, (c, net) in models.items():
        a = label_records(
            Registrar(c, net),
            pairs,
            c.train.batch_size,
            c.train.positive_threshold_voxels * c.voxel.voxel_size,
        )
        rows.update(gate_rows(name, a, c.eval.rte_threshold, c.eval.rre_threshold_deg, steps[name]))
    print(
        f"Teacher pseudo-labels on {len(pairs)} training pairs of the default world, "
        f"teacher top_k {cfg.matching.top_k}, refine_thresholds {cfg.ransac.refine_thresholds} "
        f"(right: RTE < {cfg.eval.rte_threshold} m and RRE < {cfg.eval.rre_threshold_deg} deg; "
        f"near miss: within 3x those)"
    )
    print(format_table(rows))
    write_json(args, rows, config=config_label(args.config), pairs=len(pairs))


if __name__ == "__main__":
    main()
