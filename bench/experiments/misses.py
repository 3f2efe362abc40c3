"""What direg's misses are, and whether re-scoring RANSAC's rival poses by geometry fixes them.

On the core table's test pairs and the 500 held-out ones (``bench.common.test_pairs``), each
checkpoint registers every pair with the bench protocol and ``ransac.num_rivals`` =
``--rivals``. Each miss (not a success under ``eval``'s thresholds; radar: RTE 0.5 m, RRE 1 deg)
is put in one class: *near* (RTE < 1 m and RRE < 2 deg), *heading* (RTE < 1 m, RRE >= 2 deg),
*slide* (1-25 m off: the pose of an alias, such as a guardrail shifted by whole post periods) or
*far*. The slides' offsets are listed, rounded to 0.5 m. Then, on RANSAC's hypotheses:
- *oracle*: pairs where the chosen pose or one of its rivals is right (an upper bound for any
  re-scoring of those hypotheses; rivals are unrefined, so this slightly undercounts);
- *overlap*: pairs right when the hypothesis kept is the one under which most source voxels
  have a target voxel within tau_1 (every voxel, not only the matched ones), and the same score
  less RANSAC's prior term ½(d / ``ransac.prior_sigma_m``)².

    python -m bench.experiments.misses --checkpoint CKPT... [--rivals 6] [--set KEY=VALUE]
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from bench.common import (
    add_json_arg,
    add_set_arg,
    add_threads_arg,
    checkpoint_step,
    load_bench_config,
    markdown_table,
    protocol_model,
    set_threads,
    test_pairs,
    write_json,
)
from direg_core.cloud import ScanPair
from direg_core.config import EvalConfig, inlier_threshold
from direg_core.config_io import parse_overrides, with_overrides
from direg_core.evaluation.metrics import rre_deg, rte, success_of_errors
from direg_core.registrar import Registrar
from direg_core.transforms import invert


def miss_class(t: float, r: float, cfg: EvalConfig) -> str:
    if success_of_errors(t, r, cfg):
        return "right"
    if t < 1.0:
        return "near" if r < 2.0 else "heading"
    return "slide" if t < 25.0 else "far"


def _overlap(T: np.ndarray, src: np.ndarray, tree: cKDTree, tau: float) -> float:
    return float((tree.query(src @ T[:2, :2].T + T[:2, 3])[0] < tau).sum())


def study(reg: Registrar, pairs: list[ScanPair]) -> dict[str, Any]:
    cfg = reg.cfg
    tau = inlier_threshold(cfg)
    sigma = cfg.ransac.prior_sigma_m
    classes: Counter[str] = Counter()
    slides: Counter[float] = Counter()
    oracle = overlap = overlap_prior = 0
    for p in tqdm(pairs, leave=False):
        assert p.T_gt is not None
        r = reg.register_many([p])[0]
        cands = [r.T_target_from_source, *r.T_rivals_target_from_source]
        errs = [(rte(T, p.T_gt), rre_deg(T, p.T_gt)) for T in cands]
        right = [miss_class(t, a, cfg.eval) == "right" for t, a in errs]
        kind = miss_class(*errs[0], cfg.eval)
        classes[kind] += 1
        if kind == "slide":
            slides[round(2 * errs[0][0]) / 2] += 1
        score = np.zeros(len(cands))  # no voxels (a refused cloud): the chosen pose stays
        if r.source_voxels is not None and r.target_voxels is not None:
            # The registrar's own voxels: the source's in the prior frame, so each candidate is
            # applied as its correction of the prior.
            src = r.source_voxels.points[:, :2]
            tree = cKDTree(r.target_voxels.points[:, :2])
            back = invert(p.T_prior)
            score = np.array([_overlap(T @ back, src, tree, tau) for T in cands])
        moved = np.array([np.linalg.norm(T[:2, 3] - p.T_prior[:2, 3]) for T in cands])
        penalty = 0.5 * (moved / sigma) ** 2 if sigma > 0 else 0.0 * moved
        oracle += any(right)
        overlap += right[int(np.argmax(score))]
        overlap_prior += right[int(np.argmax(score - penalty))]
    n = len(pairs)
    return {
        "pairs": n,
        "RR": 100 * classes["right"] / n,
        "classes": dict(classes),
        "slide_offsets_m": {f"{k:g}": v for k, v in sorted(slides.items())},
        "oracle_RR": 100 * oracle / n,
        "overlap_RR": 100 * overlap / n,
        "overlap_prior_RR": 100 * overlap_prior / n,
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--checkpoint", type=Path, nargs="+", required=True)
    ap.add_argument("--rivals", type=int, default=6, help="ransac.num_rivals for the study")
    ap.add_argument("--held-out", type=int, default=500, help="held-out pairs (0: none)")
    add_set_arg(ap, "a registration option for every checkpoint: --set ransac.iterations=20000")
    add_threads_arg(ap)
    add_json_arg(ap, "misses")
    args = ap.parse_args()
    set_threads(args.threads)
    base = load_bench_config(None, parse_overrides(args.set))
    cfg = with_overrides(base, {"ransac.num_rivals": args.rivals})
    _, table = test_pairs(cfg, 200)
    sets = {"table (200)": table}
    if args.held_out:
        sets[f"held out ({args.held_out})"] = test_pairs(cfg, args.held_out, held_out=True)[1]
    figures: dict[str, Any] = {}
    rows = []
    for ckpt in args.checkpoint:
        c, model = protocol_model(ckpt, cfg)
        reg = Registrar(c, model.eval())
        for name, pairs in sets.items():
            f = study(reg, pairs)
            figures[f"{ckpt}:{name}"] = {"steps": checkpoint_step(ckpt), **f}
            cls = f["classes"]
            rows.append(
                [
                    str(ckpt),
                    checkpoint_step(ckpt),
                    name,
                    f"{f['RR']:.1f}",
                    *(cls.get(k, 0) for k in ("near", "heading", "slide", "far")),
                    ", ".join(f"{k} m ×{v}" for k, v in f["slide_offsets_m"].items()),
                    f"{f['oracle_RR']:.1f}",
                    f"{f['overlap_RR']:.1f}",
                    f"{f['overlap_prior_RR']:.1f}",
                ]
            )
    head = ["checkpoint", "steps", "pairs", "RR %", "near", "heading", "slide", "far"]
    head += ["slide offsets", "oracle RR %", "overlap RR %", "overlap - prior RR %"]
    print(markdown_table(head, rows))
    write_json(args, figures)


if __name__ == "__main__":
    main()
