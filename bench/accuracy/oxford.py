"""Real radar: unsupervised DiReg training on the Oxford Radar RobotCar scans, scored against GT.

Data: the 11 consecutive Navtech scans of ``../shared/data/oxford_radar_robotcar_tiny`` (~4.8k
points each, ~700 voxels at 0.5 m), all pairs with gaps 1..3 (27 pairs, 2-6 m apart) from
``oxford_pairs``. There is no GNSS in this data set: every prior is **identity**.

Training (``train.mode=direg``, config/oxford.yaml) never sees ground truth: the scans are
copied without their GT poses before the pairs are built, so the training and validation pairs
carry ``T_gt = None``; the checkpoint kept is the one with the best *unsupervised* validation FMR
(ties: mean unsupervised inlier ratio) on the same pairs (11 scans are too few to hold any out:
this is transductive self-distillation, the paper's setting for adapting to a new sensor, not a
generalisation test). GT is read only by the scoring at the end.

Scored on the same 27 pairs, one table: the identity prior alone, 2-D point-to-point ICP from
identity (direg_core.solvers.icp, on the raw points: single scale at tau_1 = 1 m, and a
coarse-to-fine schedule 4 -> 2 -> 1 -> 0.5 m), FPFH + RANSAC (5k iterations, same voxels and
solver), an untrained network + RANSAC, and the DiReg teacher (best and last checkpoint). RR
(RTE < 0.5 m and RRE < 1 deg), mean RTE / RRE over successes, medians over all pairs, GT inlier
ratio IR (1 m) and FMR (5 %). The ``rot`` columns repeat RR / IR with every source scan rotated
about the sensor by a random heading (seeded) and the prior still identity: a network that only
works in the prior's orientation fails there (the student is trained for rotation invariance).

    python -m bench.accuracy.oxford [--minutes 5] [--quick] [--sparse K] [--json OUT]

Figures: printed, and as JSON in ``--json`` (default runs/bench/oxford.json), with the training
step count (the DiReg rows name their step).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from bench.common import (
    CONFIG_DIR,
    REPO,
    SHARED_DATA,
    add_json_arg,
    add_set_arg,
    add_threads_arg,
    network_method,
    set_threads,
    write_json,
)
from direg_core.cloud import Scan, ScanPair
from direg_core.config import DiregConfig
from direg_core.config_io import load_config, merge, parse_overrides
from direg_core.evaluation.evaluate import (
    Method,
    evaluate,
    fpfh_method,
    prior_icp_method,
    prior_method,
)
from direg_core.evaluation.metrics import format_table
from direg_core.io.datasets.oxford import load_oxford_scans, oxford_pairs, sparsify_scan
from direg_core.model import build_model
from direg_core.training.augment import transformed_scan
from direg_core.training.checkpoint import load_model_for_inference
from direg_core.training.trainer import Trainer
from direg_core.transforms import invert, se2
from direg_core.voxelize import voxelize_scan

DEFAULT_DATA = SHARED_DATA / "oxford_radar_robotcar_tiny"
MAX_GAP = 3
# 2-D ICP baselines (max correspondence distance per stage, m), fixed before looking at results.
ICP_SCHEDULES = {"ICP 2-D (1 m)": [1.0], "ICP 2-D (4>2>1>0.5 m)": [4.0, 2.0, 1.0, 0.5]}
ICP_ITERATIONS = 30


def without_gt(scans: list[Scan]) -> list[Scan]:
    """Copies of the scans with no GT pose (and no coarse pose: there is none), for training."""
    return [replace(s, T_map_from_sensor_gt=None, T_map_from_sensor_coarse=None) for s in scans]


def rotated_pairs(pairs: list[ScanPair], seed: int = 0) -> list[ScanPair]:
    """Each source rotated about its sensor by a uniform random heading; prior identity, GT
    fixed."""
    rng = np.random.default_rng(seed)
    out = []
    for p in pairs:
        R = se2(0.0, 0.0, rng.uniform(-np.pi, np.pi))
        out.append(
            ScanPair(
                transformed_scan(p.source, R),
                p.target,
                np.eye(4),
                None if p.T_gt is None else p.T_gt @ invert(R),
                p.name + ":rot",
            )
        )
    return out


def score(
    method: Method, pairs: list[ScanPair], rot: list[ScanPair], cfg: DiregConfig, label: str
) -> dict:
    row, _ = evaluate(method, pairs, cfg, label, progress=False)
    row_rot, _ = evaluate(method, rot, cfg, label + " rot", progress=False)
    row["RR rot (%)"] = f"{100 * row_rot['RR']:.1f}"
    ir = row_rot["IR"]
    row["IR rot (%)"] = f"{100 * ir:.1f}" if np.isfinite(ir) else "-"
    print(f"  scored {label}", flush=True)
    return row


def train(cfg: DiregConfig, scans: list[Scan], out: Path, progress: bool):
    """Unsupervised training on the GT-free copies of the pairs; returns (TrainResult, wall s)."""
    pairs = oxford_pairs(without_gt(scans), MAX_GAP)
    assert all(p.T_gt is None for p in pairs)
    t0 = time.perf_counter()
    res = Trainer(cfg, pairs, pairs, out).fit(progress=progress)
    return res, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--minutes", type=float, default=5.0, help="training wall-time budget (default 5)"
    )
    ap.add_argument("--quick", action="store_true", help="0.5 min of training, for a smoke run")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument(
        "--sparse",
        type=int,
        default=0,
        metavar="K",
        help="keep the K strongest returns per azimuth (400 azimuths; automotive-like "
        "density, e.g. 1 -> <= 400 points); 0: all ~4.8k points (default)",
    )
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench_oxford")
    add_threads_arg(ap)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--progress", action="store_true", help="show the training progress bar")
    add_json_arg(ap, "oxford")
    add_set_arg(
        ap,
        "override an option of config/oxford.yaml for training and scoring, "
        "e.g. --set matching.top_k=12",
    )
    args = ap.parse_args()
    set_threads(args.threads)
    t_all = time.perf_counter()
    minutes = 0.5 if args.quick else args.minutes
    cfg = load_config(
        CONFIG_DIR / "oxford.yaml",
        merge(
            parse_overrides(args.set),
            {
                "data": {"paths": [str(args.data)]},
                "train": {
                    "epochs": 10**5,
                    "time_budget_s": 60.0 * minutes,
                    "seed": args.seed,
                    "val_every_steps": 4 if args.quick else 12,
                    "checkpoint_every_steps": 10**6,
                    "num_threads": args.threads,
                },
            },
        ),
    )

    scans = load_oxford_scans(args.data)
    if args.sparse > 0:
        scans = [sparsify_scan(s, k=args.sparse) for s in scans]
    pairs = oxford_pairs(scans, MAX_GAP)  # with GT: for scoring only
    rot = rotated_pairs(pairs, args.seed)
    dist = [np.hypot(*p.T_gt[:2, 3]) for p in pairs]
    yaw = [abs(np.degrees(np.arctan2(p.T_gt[1, 0], p.T_gt[0, 0]))) for p in pairs]
    nvox = [len(voxelize_scan(s, cfg.voxel)) for s in scans]
    print(
        f"Oxford Radar RobotCar tiny: {len(scans)} scans, {np.mean([len(s) for s in scans]):.0f} "
        f"points/scan"
        f"{f' (sparsified: {args.sparse} strongest per azimuth)' if args.sparse else ''}, "
        f"{np.mean(nvox):.0f} voxels/scan at {cfg.voxel.voxel_size} m; {len(pairs)} pairs (gaps "
        f"1..{MAX_GAP}), GT distance {min(dist):.1f}-{max(dist):.1f} m, "
        f"|yaw| <= {max(yaw):.2f} deg; "
        f"prior = identity (no GNSS)",
        flush=True,
    )

    # Untrained network: the same seed as the trainer's initialisation.
    torch.manual_seed(args.seed)
    untrained = build_model(cfg)

    print(
        f"training direg for {minutes:g} min (CPU, {args.threads} thread(s)), no GT ...", flush=True
    )
    res, train_wall = train(cfg, scans, args.out, args.progress)
    v = res.last_validation
    print(
        f"  {res.steps} steps x batch {cfg.train.batch_size} = {res.epochs:.1f} epochs in "
        f"{train_wall:.0f} s ({res.pairs_per_s:.2f} pairs/s), stopped by {res.stopped_by}; "
        f"best unsupervised val FMR {res.best_fmr:.3f} at step {res.best_step}; last val FMR "
        f"{v.fmr:.3f}, unsup. IR {v.mean_inlier_ratio:.3f}",
        flush=True,
    )

    rows: dict[str, dict] = {}
    rows["identity prior"] = score(prior_method(), pairs, rot, cfg, "identity prior")
    for name, stages in ICP_SCHEDULES.items():
        rows[name] = score(prior_icp_method(stages, ICP_ITERATIONS), pairs, rot, cfg, name)
    rows["FPFH + RANSAC"] = score(fpfh_method(cfg), pairs, rot, cfg, "FPFH + RANSAC")
    rows["untrained net + RANSAC"] = score(
        network_method(cfg, untrained), pairs, rot, cfg, "untrained"
    )
    ckpts = {
        f"DiReg best (step {res.best_step})": res.best_checkpoint,
        f"DiReg last (step {res.steps})": res.last_checkpoint,
    }
    for name, path in ckpts.items():
        if path is None or (name.startswith("DiReg last") and res.best_step == res.steps):
            continue
        _, model = load_model_for_inference(path)
        rows[name] = score(network_method(cfg, model), pairs, rot, cfg, name)

    print(
        f"\nOxford Radar RobotCar, {len(pairs)} pairs, RR: RTE < {cfg.eval.rte_threshold} m and "
        f"RRE < {cfg.eval.rre_threshold_deg} deg; IR / FMR at {cfg.eval.fmr_inlier_distance} m / "
        f"{100 * cfg.eval.fmr_inlier_ratio:.0f} %; rot = source rotated by a random heading"
    )
    print(format_table(rows))
    print(f"wall time {time.perf_counter() - t_all:.0f} s (training {train_wall:.0f} s)")
    write_json(
        args,
        {
            "rows": rows,
            "train": {
                "steps": res.steps,
                "epochs": res.epochs,
                "wall_s": train_wall,
                "pairs_per_s": res.pairs_per_s,
                "best_step": res.best_step,
                "best_val_fmr": res.best_fmr,
                "stopped_by": res.stopped_by,
            },
        },
        config="config/oxford.yaml",
        minutes=minutes,
    )


if __name__ == "__main__":
    main()
