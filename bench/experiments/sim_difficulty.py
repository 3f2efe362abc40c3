"""How hard is the default simulated world? Reference registration figures on its test pairs.

Simulates the default world and fleet, mines the default pairs (``data.mining``), and scores on
a seeded sample of the *test* split:
  - the GNSS prior alone (target: RR < 5 %), and ICP from it (coarse to fine, 4-2-1 m: what a
    prior invites before any features),
  - FPFH + RANSAC (the project's baseline; target: well under 50 %),
  - an untrained network + RANSAC (random-init ResUNet through the Registrar; well under 50 %),
  - a hand-made context descriptor (RCS-weighted occupancy around each point) + RANSAC: a
    learnability proxy, a function of the observable input that a network could learn,
  - an oracle: correspondences by the true scatterer identity of each detection (no descriptor
    can do better), which shows how much consistent structure a trained network can find,
  - optionally (--supervised MIN) a network trained with GT poses for MIN minutes.
Per road kind (city / rural / highway) too, plus pair statistics.

The config is ``--config`` (default: the built-in defaults; ``--config paper``: the paper's
settings) with ``--set`` overrides.

    python -m bench.experiments.sim_difficulty [--quick] [--pairs N] [--supervised MIN]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from bench.common import (
    CONFIG_HELP,
    add_config_arg,
    add_json_arg,
    add_set_arg,
    config_label,
    load_bench_config,
    sample_pairs,
    write_json,
)
from direg_core.cloud import ScanPair
from direg_core.config import DiregConfig, inlier_threshold
from direg_core.config_io import parse_overrides
from direg_core.evaluation.evaluate import evaluate, fpfh_method, prior_icp_baseline, prior_method
from direg_core.evaluation.metrics import format_table
from direg_core.io.pairs import format_pair_statistics, mine_pairs, pair_statistics
from direg_core.sim.drives import SimDrive, simulate_fleet
from direg_core.sim.radar import Detections
from direg_core.sim.scene import DRIVE_ID_BASE, World
from direg_core.sim.world import simulate_world
from direg_core.solvers import solve


def road_kind(world: World, xy: np.ndarray) -> str:
    """Kind of the road nearest to a map position."""
    best, kind = np.inf, ""
    for r in world.roads:
        d = np.min(np.linalg.norm(r.centerline - xy, axis=1))
        if d < best:
            best, kind = d, r.kind
    return kind


def oracle_method(cfg: DiregConfig, labels: dict[int, Detections]):
    """Correspondences by true static-scatterer id (others matched to a random target point)."""
    rng = np.random.default_rng(0)
    tau = inlier_threshold(cfg)

    def run(pair: ScanPair) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ls, lt = labels[id(pair.source)], labels[id(pair.target)]
        T = pair.T_prior
        src = pair.source.points[:, :2] @ T[:2, :2].T + T[:2, 3]
        tgt = pair.target.points[:, :2]
        pos = {int(s): k for k, s in enumerate(lt.source) if 0 <= s < DRIVE_ID_BASE}
        j = np.array([pos.get(int(s), -1) if 0 <= s < DRIVE_ID_BASE else -1 for s in ls.source])
        miss = j < 0
        j[miss] = rng.integers(len(tgt), size=int(miss.sum()))
        res = solve(src, tgt[j], 2, tau, cfg.ransac)
        return res.T @ T, src, tgt[j]

    return run


def context_descriptors(
    xy: np.ndarray, rcs: np.ndarray, half: float = 12.0, cell: float = 2.0
) -> np.ndarray:
    """Hand-made context descriptor: RCS-weighted occupancy of a (2 half)^2 m window, L2-normed.

    Weights rise from 0 at -10 dBsm to 1 at +10 dBsm, so weak clutter (vegetation, ground, kerbs)
    barely counts and strong stable targets (poles, signs, corners, posts) dominate: the kind of
    function a trained network can represent and an untrained one does not pick.
    """
    from scipy.spatial import cKDTree

    n = int(2 * half / cell)
    w = np.clip((rcs + 10.0) / 20.0, 0.0, 1.0)
    out = np.zeros((len(xy), n * n))
    for i, nb in enumerate(cKDTree(xy).query_ball_point(xy, half * 1.415)):
        nb = np.asarray(nb)
        off = np.floor((xy[nb] - xy[i] + half) / cell).astype(int)
        ok = np.all((off >= 0) & (off < n), axis=1)
        np.add.at(out[i], off[ok, 0] * n + off[ok, 1], w[nb[ok]])
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-9)


def context_method(cfg: DiregConfig):
    """Learnability proxy: the hand-made context descriptor + the project's RANSAC."""
    from direg_core.voxelize import voxelize_scan

    tau = inlier_threshold(cfg)

    def run(pair: ScanPair) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sv = voxelize_scan(pair.source, cfg.voxel, pair.T_prior)
        tv = voxelize_scan(pair.target, cfg.voxel)
        rs = pair.source.feature("rcs")[sv.kept]
        rt = pair.target.feature("rcs")[tv.kept]
        fs, ft = context_descriptors(sv.points, rs), context_descriptors(tv.points, rt)
        j = np.argmax(fs @ ft.T, axis=1)
        res = solve(sv.points, tv.points[j], 2, tau, cfg.ransac)
        return res.T @ pair.T_prior, sv.points, tv.points[j]

    return run


def untrained_method(cfg: DiregConfig, seed: int = 0):
    """A randomly initialised network + RANSAC through the project's Registrar."""
    import torch

    from direg_core.evaluation.evaluate import learned_method
    from direg_core.model.resunet import build_model
    from direg_core.registrar import Registrar

    torch.manual_seed(seed)
    model = build_model(cfg).eval()
    return learned_method(Registrar(cfg, model, "cpu"))


def supervised_method(
    cfg: DiregConfig,
    train_pairs: list[ScanPair],
    val_pairs: list[ScanPair],
    minutes: float,
    out: Path,
):
    """Train in supervised mode (GT poses) for ``minutes``; (the kept model's method, its step,
    the steps trained)."""
    from direg_core.evaluation.evaluate import learned_method
    from direg_core.registrar import Registrar
    from direg_core.training.trainer import Trainer

    cfg.train.mode = "supervised"
    cfg.train.time_budget_s = minutes * 60.0
    cfg.train.epochs = 1000
    from direg_core.training.checkpoint import load_model_for_inference

    result = Trainer(cfg, train_pairs, val_pairs, out).fit(progress=False)
    _, model = load_model_for_inference(result.best_checkpoint, "cpu")
    return learned_method(Registrar(cfg, model, "cpu")), result.best_step, result.steps


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="40 test pairs instead of 200")
    ap.add_argument("--pairs", type=int, default=None, help="test pairs to score")
    add_config_arg(ap, CONFIG_HELP)
    ap.add_argument("--no-network", action="store_true", help="skip the untrained network")
    ap.add_argument("--supervised", type=float, default=0.0, help="minutes of supervised training")
    ap.add_argument("--out", type=Path, default=Path("runs/bench_sim_difficulty"))
    add_set_arg(ap, "config override, e.g. sim.radar.ground_clutter=30 (repeatable)")
    add_json_arg(ap, "sim_difficulty")
    args = ap.parse_args()
    cfg = load_bench_config(args.config, parse_overrides(args.set))
    n_pairs = args.pairs or (40 if args.quick else 200)

    t0 = time.perf_counter()
    world = simulate_world(cfg.sim)
    drives: list[SimDrive] = simulate_fleet(cfg.sim, world)
    t_sim = time.perf_counter() - t0
    scans = [s for d in drives for s in d.scans]
    labels = {id(s): det for d in drives for s, det in zip(d.scans, d.detections)}
    counts = np.array([len(s) for s in scans])
    print(
        f"world: {world.length / 1000:.1f} km of road, {len(world.static)} static scatterers; "
        f"{len(drives)} drives, {len(scans)} scans in {t_sim:.1f} s; detections per scan "
        f"mean {counts.mean():.0f} (5-95 %: {np.percentile(counts, 5):.0f}-"
        f"{np.percentile(counts, 95):.0f})"
    )
    splits = mine_pairs(scans, cfg.data.mining)
    pair_stats = pair_statistics(splits, overlap_radius=1.0)
    print(format_pair_statistics(pair_stats))

    test = splits["test"]
    sample = sample_pairs(test, n_pairs, seed=0)
    kinds = [road_kind(world, p.source.T_map_from_sensor_gt[:2, 3]) for p in sample]
    print(
        f"scoring {len(sample)} test pairs: "
        + ", ".join(f"{k} {kinds.count(k)}" for k in ("city", "rural", "highway"))
    )

    icp_name, icp_baseline = prior_icp_baseline(cfg)
    methods = {
        "GNSS prior": prior_method(),
        icp_name: icp_baseline,
        "FPFH + RANSAC": fpfh_method(cfg),
    }
    if not args.no_network:
        methods["untrained net + RANSAC"] = untrained_method(cfg)
    methods["context descriptor + RANSAC"] = context_method(cfg)
    methods["oracle ids + RANSAC"] = oracle_method(cfg, labels)
    if args.supervised > 0:
        method, best_step, steps = supervised_method(
            cfg, splits["train"], splits["val"], args.supervised, args.out / "supervised"
        )
        methods[f"supervised {args.supervised:g} min (step {best_step} of {steps})"] = method
    rows: dict[str, dict[str, float]] = {}
    for name, method in methods.items():
        t0 = time.perf_counter()
        summary, records = evaluate(method, sample, cfg, label=name, progress=False)
        rows[name] = summary
        for kind in ("city", "rural", "highway"):
            ok = [r for r, k in zip(records, kinds) if k == kind]
            if ok:
                from direg_core.evaluation.metrics import summarize

                rows[f"  {name} / {kind}"] = summarize(ok, cfg.eval)
        print(
            f"{name}: RR {summary['RR'] * 100:.1f} % ({time.perf_counter() - t0:.1f} s)", flush=True
        )
    print(format_table(rows))
    write_json(
        args,
        rows,
        config=config_label(args.config),
        world={
            "road_km": world.length / 1000,
            "static_scatterers": len(world.static),
            "drives": len(drives),
            "scans": len(scans),
            "sim_s": t_sim,
            "detections_per_scan_mean": float(counts.mean()),
            "detections_per_scan_p5_p95": [
                float(np.percentile(counts, 5)),
                float(np.percentile(counts, 95)),
            ],
        },
        pair_statistics=pair_stats,
        test_pairs=len(sample),
        road_kinds={k: kinds.count(k) for k in ("city", "rural", "highway")},
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
