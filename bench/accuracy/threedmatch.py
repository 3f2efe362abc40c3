"""3-D: the radar code at 5 cm voxels on the three real 3DMatch fragment pairs, scored against GT.

Data: ``../shared/data/3dmatch_demo_pairs`` (7-scenes-redkitchen; pairs 0<-6 of 3DMatch, 21<-34
and 0<-7 of 3DLoMatch, overlaps 35 / 11 / 29 %), GT from their gt.log matrices, identity priors
(fragments are in their own camera frames: there is no coarse pose). config/3dmatch.yaml: 5 cm
voxels, constant input features, open3d RANSAC 10k iterations (tau_1 = 10 cm, edge-length
and distance checkers) + point-to-point ICP at 0.07 m.

Methods, on the same pairs and voxels: FPFH + RANSAC (+ ICP), an untrained network + RANSAC
(+ ICP), and a short unsupervised ``direg`` run on these three fragment pairs (EMA teacher from
random initialisation registering the un-augmented pairs, student on rotated copies, model kept by
the unsupervised validation FMR on the same pairs; ``T_gt`` is removed from the pairs it gets).
With 3 pairs and a few minutes of CPU this is a **smoke-level** self-distillation: it shows that
the 3-D path of the same trainer, teacher and registrar runs end to end on real fragments; it is
not a trained 3DMatch model (DiReg / FCGF train on ~7k pairs for tens of GPU-hours), and a teacher
that cannot register the pairs at initialisation gives it only wrong pseudo-labels to learn from.

Metrics (config/3dmatch.yaml ``eval``): FMR (GT inlier distance 0.1 m, inlier ratio > 5 %), IR,
RR (RTE < 0.3 m and RRE < 15 deg), RTE / RRE (means over successes; medians over all), and a
per-pair table. Input reduction, stated: every fragment is first thinned to one point per 1 cm
cell (the MAC pair is raw ~6 mm full resolution, 250k points; the others are ~1.2 cm already), so
the per-step re-augmentation is cheap; the 5 cm voxels the network and RANSAC see are unchanged
up to which point represents a voxel. No cropping.

    python -m bench.accuracy.threedmatch [--minutes 5] [--quick] [--json OUT]

Figures: printed, and as JSON in ``--json`` (default runs/bench/threedmatch.json), with the
training step count of every trained row.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import torch

from bench.common import (
    CONFIG_DIR,
    REPO,
    SHARED_DATA,
    add_json_arg,
    add_threads_arg,
    network_method,
    set_threads,
    write_json,
)
from direg_core.cloud import Scan
from direg_core.config_io import load_config
from direg_core.evaluation.evaluate import Method, evaluate, fpfh_method
from direg_core.evaluation.metrics import format_table, rre_deg, rte
from direg_core.io.datasets.threedmatch import load_demo_pairs
from direg_core.model import build_model
from direg_core.training.checkpoint import load_model_for_inference
from direg_core.training.trainer import Trainer
from direg_core.voxelize import voxelize_points, voxelize_scan

DEFAULT_DATA = SHARED_DATA / "3dmatch_demo_pairs"
THIN_VOXEL = 0.01  # m: one point per 1 cm cell before anything else


def thin(scan: Scan, cell: float = THIN_VOXEL) -> Scan:
    """One point per ``cell`` (the first in the cell), features kept."""
    v = voxelize_points(scan.points, scan.features, cell)
    return replace(scan, points=scan.points[v.kept], features=scan.features[v.kept])


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--minutes", type=float, default=5.0, help="training wall-time budget (default 5)"
    )
    ap.add_argument("--quick", action="store_true", help="3 training steps, for a smoke run")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench_3dmatch")
    add_threads_arg(ap)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--progress", action="store_true", help="show the training progress bar")
    add_json_arg(ap, "threedmatch")
    args = ap.parse_args()
    set_threads(args.threads)
    t_all = time.perf_counter()
    train_over = (
        {"max_steps": 3} if args.quick else {"epochs": 10**5, "time_budget_s": 60.0 * args.minutes}
    )
    cfg = load_config(
        CONFIG_DIR / "3dmatch.yaml",
        {
            "data": {"paths": [str(args.data)]},
            "train": {
                **train_over,
                "seed": args.seed,
                "val_pairs": 0,
                "val_every_steps": 5,
                "checkpoint_every_steps": 10**6,
                "num_threads": args.threads,
            },
        },
    )

    raw = load_demo_pairs(args.data)
    pairs = [replace(p, source=thin(p.source), target=thin(p.target)) for p in raw]
    print(
        "3DMatch demo pairs (7-scenes-redkitchen), identity priors; points raw -> 1 cm thinned -> "
        f"{cfg.voxel.voxel_size * 100:.0f} cm voxels:"
    )
    for r, p in zip(raw, pairs):
        nv = [len(voxelize_scan(s, cfg.voxel)) for s in (p.source, p.target)]
        print(
            f"  {p.name}: source {len(r.source)} -> {len(p.source)} -> {nv[0]}, target "
            f"{len(r.target)} -> {len(p.target)} -> {nv[1]}"
        )

    torch.manual_seed(args.seed)
    untrained = build_model(cfg)

    budget = "3 steps" if args.quick else f"{args.minutes:g} min"
    print(
        f"training direg for {budget} (CPU, {args.threads} thread(s)) on the 3 pairs, no GT ...",
        flush=True,
    )
    train_pairs = [replace(p, T_gt=None) for p in pairs]
    t0 = time.perf_counter()
    res = Trainer(cfg, train_pairs, train_pairs, args.out).fit(progress=args.progress)
    train_wall = time.perf_counter() - t0
    v = res.last_validation
    print(
        f"  {res.steps} steps x {min(cfg.train.batch_size, len(pairs))} pairs "
        f"in {train_wall:.0f} s "
        f"({res.pairs_per_s:.2f} pairs/s), stopped by {res.stopped_by}; best unsupervised val FMR "
        f"{res.best_fmr:.3f} at step {res.best_step}; last val FMR {v.fmr:.3f}, unsup. IR "
        f"{v.mean_inlier_ratio:.4f}",
        flush=True,
    )

    methods: dict[str, Method] = {
        "FPFH + RANSAC + ICP": fpfh_method(cfg),
        "untrained net + RANSAC + ICP": network_method(cfg, untrained),
    }
    if res.best_checkpoint is not None:
        init = " = the untrained init" if res.best_step == 0 else ""
        methods[f"DiReg smoke, best (step {res.best_step}{init})"] = network_method(
            cfg, load_model_for_inference(res.best_checkpoint)[1]
        )
    if res.best_step != res.steps:
        methods[f"DiReg smoke, last (step {res.steps})"] = network_method(
            cfg, load_model_for_inference(res.last_checkpoint)[1]
        )
    rows, per_pair = {}, {}
    for name, m in methods.items():
        rows[name], recs = evaluate(m, pairs, cfg, name, progress=False)
        per_pair[name] = [
            (r.name.split(":")[0], rte(r.T_est, r.T_gt), rre_deg(r.T_est, r.T_gt), r.inlier_ratio)
            for r in recs
        ]
        print(f"  scored {name}", flush=True)

    e = cfg.eval
    print(
        f"\n3DMatch demo pairs, {len(pairs)} pairs, RR: RTE < {e.rte_threshold} m and RRE < "
        f"{e.rre_threshold_deg} deg; FMR: GT inlier ratio (at {e.fmr_inlier_distance} m) > "
        f"{100 * e.fmr_inlier_ratio:.0f} %"
    )
    print(format_table(rows))
    print("\nper pair: RTE (m) / RRE (deg) / GT IR (%)")
    names = [n for n, *_ in next(iter(per_pair.values()))]
    print("| method | " + " | ".join(names) + " |\n|---|" + "---|" * len(names))
    for m, recs in per_pair.items():
        print(
            f"| {m} | "
            + " | ".join(f"{a:.3f} / {b:.2f} / {100 * c:.1f}" for _, a, b, c in recs)
            + " |"
        )
    print(f"wall time {time.perf_counter() - t_all:.0f} s (training {train_wall:.0f} s)")
    write_json(
        args,
        {
            "rows": rows,
            "per_pair": per_pair,
            "train": {
                "steps": res.steps,
                "wall_s": train_wall,
                "pairs_per_s": res.pairs_per_s,
                "best_step": res.best_step,
                "best_val_fmr": res.best_fmr,
                "stopped_by": res.stopped_by,
            },
        },
        config="config/3dmatch.yaml",
        minutes=None if args.quick else args.minutes,
    )


if __name__ == "__main__":
    main()
