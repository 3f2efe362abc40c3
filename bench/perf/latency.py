"""Registration latency and training throughput on CPU, each beside FPFH + RANSAC in the same run.

1. Latency of one pair with the ``Registrar`` and a freshly built (untrained) network, 5k-iteration
   2-D RANSAC, no ICP, split into network (voxelisation + sparse-conv forward of both clouds),
   matching (feature NN, faiss) and solver (RANSAC + refit + inlier count); beside FPFH + RANSAC
   on the same pairs (``fpfh_register``, the baseline every table scores), split into descriptor
   (voxelisation + FPFH of both clouds), matching (the same NN) and solver (the same RANSAC;
   ``fpfh_register(timings=...)``), total including its input checks. Median and p95
   over the pairs after a warm-up. The network's cost does not depend on its weights (same layers,
   same voxels); RANSAC draws up to 5k samples but stops at the 0.999-confidence bound of its best
   inlier fraction, so its cost does (the samples drawn are shown, median / p95). Two pair sets:
   - ~500-point radar pairs: the 27 real Oxford Radar RobotCar pairs (gaps 1..3, identity prior,
     config/oxford.yaml), each scan thinned to 500 random points (seeded) of its ~4.8k, each pair
     registered ``--reps`` times (skipped where ../shared/data is absent);
   - the radar simulator's default-world test pairs (``--config``: default the built-in defaults,
     ``--config paper`` the paper's settings; GNSS-grade prior), whose scans hold ~100 detections
     after the simulator's detection model;
   - a stream: the first scans of the default world's first drive, each registered to the one
     before it with the GNSS prior (register_node's consecutive mode), with each scan's features
     computed once and reused by the next pair (``Registrar.from_checkpoint``'s ``cached_scans``,
     as register_node) and, beside, computed for every pair.
2. Training throughput: a short ``direg`` run (default 20 steps of batch 8) from random
   initialisation on the simulator's training split (``direg_core.sources.training_pairs`` with
   the default config; simulating takes 30-80 s), pairs/s over the steps (validation excluded) and
   the per-step split; beside FPFH + RANSAC registrations/s and the network's batched inference
   (``register_many``, 8 pairs per forward) pairs/s on the same training pairs.

    python -m bench.perf.latency [--quick] [--pairs 40] [--steps 20] [--threads 1]

Figures: printed, and as JSON in ``--json`` (default runs/bench/latency.json).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench.common import (
    CONFIG_DIR,
    SHARED_DATA,
    TRAIN_STAGES,
    add_config_arg,
    add_json_arg,
    add_threads_arg,
    config_label,
    load_bench_config,
    median_p95,
    set_threads,
    write_json,
)
from direg_core.cloud import Scan, ScanPair
from direg_core.config import DiregConfig
from direg_core.config_io import load_config
from direg_core.evaluation.baselines import fpfh_register
from direg_core.model import build_model
from direg_core.registrar import STREAM_CACHE, Registrar
from direg_core.sim.drives import simulate_drive
from direg_core.sim.world import simulate_world
from direg_core.sources import training_pairs
from direg_core.training.trainer import Trainer
from direg_core.transforms import invert
from direg_core.voxelize import voxelize_scan

WARMUP = 2
STAGES = TRAIN_STAGES


def stats(rows: list[dict[str, float]]) -> dict[str, tuple[float, float]]:
    """(median, p95) of every key of ``rows``."""
    return {k: median_p95([r[k] for r in rows]) for k in rows[0]}


def latency(cfg: DiregConfig, pairs: list[ScanPair], reps: int = 1) -> dict:
    torch.manual_seed(0)
    reg = Registrar(cfg, build_model(cfg).eval(), "cpu")
    net, fpfh = [], []
    for k, p in enumerate([p for p in pairs for _ in range(reps)]):
        t0 = time.perf_counter()
        r = reg.register(p.source, p.target, p.T_prior)
        total = time.perf_counter() - t0
        split: dict[str, float] = {}
        t1 = time.perf_counter()
        res = fpfh_register(
            p.source.points,
            p.target.points,
            cfg.voxel.dim,
            cfg.voxel.voxel_size,
            cfg.ransac,
            cfg.icp,
            T_prior=p.T_prior,
            top_k=cfg.matching.top_k,
            timings=split,
        )
        t_fpfh = time.perf_counter() - t1
        if k < WARMUP:
            continue
        net.append({**r.timings, "total": total, "iterations": float(r.ransac_iterations)})
        fpfh.append({**split, "total": t_fpfh, "iterations": float(res.iterations)})
    return {
        "network + RANSAC (fresh model)": stats(net),
        "FPFH + RANSAC": stats(fpfh),
        "n": len(net),
    }


def stream_latency(cfg: DiregConfig, scans: list[Scan]) -> dict:
    """Each scan registered to the one before it with the GNSS prior (register_node's consecutive
    mode), the network's features of a scan reused from the pair before (``cached_scans``, what
    ``Registrar.from_checkpoint`` and register_node use) or computed for every pair; FPFH beside.
    """
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    out: dict = {}
    for name, cache in (
        ("network + RANSAC, a scan's features reused", STREAM_CACHE),
        ("network + RANSAC, features per pair", 0),
    ):
        reg = Registrar(cfg, model, "cpu", cached_scans=cache)
        rows, fpfh = [], []
        for k in range(1, len(scans)):
            prev, cur = scans[k - 1], scans[k]
            assert prev.T_map_from_sensor_coarse is not None
            assert cur.T_map_from_sensor_coarse is not None
            prior = invert(prev.T_map_from_sensor_coarse) @ cur.T_map_from_sensor_coarse
            t0 = time.perf_counter()
            r = reg.register(cur, prev, prior)
            total = time.perf_counter() - t0
            if k <= WARMUP:
                continue
            rows.append({**r.timings, "total": total, "iterations": float(r.ransac_iterations)})
            if cache:  # FPFH once, beside the first
                split: dict[str, float] = {}
                t1 = time.perf_counter()
                res = fpfh_register(
                    cur.points,
                    prev.points,
                    cfg.voxel.dim,
                    cfg.voxel.voxel_size,
                    cfg.ransac,
                    cfg.icp,
                    T_prior=prior,
                    top_k=cfg.matching.top_k,
                    timings=split,
                )
                t_fpfh = time.perf_counter() - t1
                fpfh.append({**split, "total": t_fpfh, "iterations": float(res.iterations)})
        out[name] = stats(rows)
        if fpfh:
            out["FPFH + RANSAC"] = stats(fpfh)
        out["n"] = len(rows)
    return out


def print_latency(label: str, result: dict) -> None:
    """One table row per method of ``result`` (``latency`` / ``stream_latency``)."""
    for name, s in result.items():
        if name == "n":
            continue
        cells = [
            f"{1000 * s[k][0]:.1f} / {1000 * s[k][1]:.1f}" if k in s else "-"
            for k in ("network", "matching", "solver", "total")
        ]
        it = f"{s['iterations'][0]:.0f} / {s['iterations'][1]:.0f}" if "iterations" in s else "-"
        print(
            f"| {label} (n={result['n']}) | {name} | " + " | ".join(cells) + f" | {it} |",
            flush=True,
        )


def oxford_500(data: Path, seed: int = 0) -> list[ScanPair] | None:
    """The 27 Oxford pairs, every scan thinned to 500 random points; None without the data."""
    if not data.is_dir():
        return None
    from direg_core.io.datasets.oxford import load_oxford_scans, oxford_pairs, sparsify_scan

    scans = [
        sparsify_scan(s, method="random", num_points=500, seed=seed + k)
        for k, s in enumerate(load_oxford_scans(data))
    ]
    return oxford_pairs(scans, max_gap=3)


def stream_scans(cfg: DiregConfig, n: int) -> list[Scan]:
    """The first ``n`` scans of the default world's first drive, in time order."""
    world = simulate_world(cfg.sim)
    return simulate_drive(cfg.sim, world, 0).scans[:n]


def describe(pairs: list[ScanPair], cfg: DiregConfig) -> str:
    npts = [len(s) for p in pairs for s in (p.source, p.target)]
    nvox = [len(voxelize_scan(s, cfg.voxel)) for p in pairs for s in (p.source, p.target)]
    return (
        f"{len(pairs)} pairs, {np.mean(npts):.0f} points/scan ({min(npts)}-{max(npts)}), "
        f"{np.mean(nvox):.0f} voxels/scan at {cfg.voxel.voxel_size} m"
    )


def throughput(
    cfg: DiregConfig,
    train: list[ScanPair],
    val: list[ScanPair],
    steps: int,
    n_baseline: int,
    config: str | Path | None = None,
) -> dict:
    tcfg = load_bench_config(
        config,
        {
            "train": {
                "mode": "direg",
                "max_steps": steps,
                "val_pairs": len(val),
                "val_every_steps": 10**6,
                "checkpoint_every_steps": 10**6,
                "num_threads": torch.get_num_threads(),
            }
        },
    )
    with tempfile.TemporaryDirectory() as tmp:
        torch.manual_seed(0)
        res = Trainer(tcfg, train, val, tmp).fit(progress=False)
    t = res.timings
    ms = {k: 1000 * t.get(k, 0.0) for k, _ in STAGES}
    ms["teacher other"] = 1000 * (
        t.get("teacher", 0.0)
        - sum(t.get(k, 0.0) for k in ("teacher_net", "teacher_nn", "teacher_ransac"))
    )
    base = train[:n_baseline]
    t0 = time.perf_counter()
    for p in base:
        fpfh_register(
            p.source.points,
            p.target.points,
            cfg.voxel.dim,
            cfg.voxel.voxel_size,
            cfg.ransac,
            cfg.icp,
            T_prior=p.T_prior,
            top_k=cfg.matching.top_k,
        )
    fpfh_pps = len(base) / (time.perf_counter() - t0)
    torch.manual_seed(0)
    reg = Registrar(cfg, build_model(cfg).eval(), "cpu")
    reg.register_many(base[:2])  # warm-up
    t0 = time.perf_counter()
    for s in range(0, len(base), 8):
        reg.register_many(base[s : s + 8])
    inf_pps = len(base) / (time.perf_counter() - t0)
    return {
        "train_pairs_per_s": res.pairs_per_s,
        "steps": res.steps,
        "ms": ms,
        "step_ms": sum(ms.values()),
        "fpfh_pairs_per_s": fpfh_pps,
        "inference_pairs_per_s": inf_pps,
        "n_baseline": len(base),
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="10 latency pairs, 3 training steps")
    ap.add_argument(
        "--pairs",
        type=int,
        default=40,
        help="simulated latency pairs (the first WARMUP not counted)",
    )
    ap.add_argument("--steps", type=int, default=20, help="training steps (batch 8)")
    ap.add_argument("--reps", type=int, default=2, help="registrations per Oxford pair")
    ap.add_argument("--oxford", type=Path, default=SHARED_DATA / "oxford_radar_robotcar_tiny")
    add_threads_arg(ap)
    add_config_arg(ap)
    add_json_arg(ap, "latency")
    args = ap.parse_args()
    set_threads(args.threads)
    n_lat, steps = (10, 3) if args.quick else (args.pairs, args.steps)
    reps = 1 if args.quick else args.reps
    cfg = load_bench_config(args.config)
    t_all = time.perf_counter()
    print(
        f"CPU, torch threads {args.threads}, RANSAC up to {cfg.ransac.iterations} samples "
        f"(confidence stop {cfg.ransac.confidence}), "
        f"{WARMUP} warm-up registrations per set not counted",
        flush=True,
    )
    sets = []
    ox = oxford_500(args.oxford)
    if ox is not None:
        ox_cfg = load_config(CONFIG_DIR / "oxford.yaml")
        ox = ox[:n_lat] if args.quick else ox
        print(f"Oxford, 500 points: {describe(ox, ox_cfg)}, x{reps} repetitions", flush=True)
        sets.append(("Oxford 500 pts", ox_cfg, ox, reps))
    else:
        print(f"(no Oxford data at {args.oxford}: the ~500-point set is skipped)")
    t0 = time.perf_counter()
    splits = training_pairs(cfg)
    t_sim = time.perf_counter() - t0
    test, train, val = splits["test"][:n_lat], splits["train"], splits["val"][:8]
    print(
        f"simulated default world in {t_sim:.0f} s: {len(train)} train / "
        f"{len(splits['val'])} val / "
        f"{len(splits['test'])} test pairs; latency on the first {describe(test, cfg)}",
        flush=True,
    )
    sets.append(("sim", cfg, test, 1))

    lat = {}
    print("\nregistration latency per pair, ms: median / p95")
    print(
        "| pairs | method | network or descriptor | matching | solver | total | RANSAC samples |\n"
        "|---|---|---|---|---|---|---|"
    )
    for label, c, ps, r in sets:
        lat[label] = latency(c, ps, r)
        print_latency(label, lat[label])
    stream = stream_scans(cfg, n_lat + 1)
    lat["sim stream"] = stream_latency(cfg, stream)
    print_latency("sim stream", lat["sim stream"])

    thr = throughput(
        cfg,
        train,
        val,
        steps,
        n_baseline=min(len(train), 16 if args.quick else 40),
        config=args.config,
    )
    print(
        f"\nthroughput, pairs/s (training: {thr['steps']} direg steps of batch "
        f"{cfg.train.batch_size} from random init; baselines on the first {thr['n_baseline']} "
        f"training pairs)"
    )
    print("| what | pairs/s |\n|---|---|")
    print(
        f"| direg training (teacher registration + student step) | {thr['train_pairs_per_s']:.2f} |"
    )
    print(
        "| network + RANSAC inference (register_many, batch 8) | "
        f"{thr['inference_pairs_per_s']:.2f} |"
    )
    print(f"| FPFH + RANSAC registration (fpfh_register) | {thr['fpfh_pairs_per_s']:.2f} |")
    print("\ndireg training step split, ms per step (batch 8):")
    print(
        "| "
        + " | ".join(n for _, n in STAGES)
        + " | teacher other | step |\n|"
        + "---|" * (len(STAGES) + 2)
    )
    print(
        "| "
        + " | ".join(f"{thr['ms'][k]:.0f}" for k, _ in STAGES)
        + f" | {thr['ms']['teacher other']:.0f} | {thr['step_ms']:.0f} |"
    )
    wall = time.perf_counter() - t_all
    print(f"wall time {wall:.0f} s (simulation {t_sim:.0f} s)")
    write_json(
        args,
        {"latency_s": lat, "throughput": thr, "sim_s": t_sim, "wall_s": wall},
        config=config_label(args.config),
    )


if __name__ == "__main__":
    main()
