"""Training throughput (pairs/s) per mode, with the time split of a step, beside FPFH + RANSAC.

Radar-like synthetic pairs (FINDINGS' setting: ~240 returns per scan along guardrails and posts,
RCS per return, cross-lane pairs ~4 m apart, a GNSS-grade prior) and the real ResUNet at the
default config (batch 8, 2-D RANSAC 5k iterations). Per mode it runs a short ``Trainer.fit`` and
reports the mean per step of: data (augment, voxelise, positives), teacher forward, NN matching,
RANSAC, student forward + loss, backward + optimiser + EMA. SGP's labelling round (FPFH over all
training pairs) is reported on its own. ``--overlap`` adds the EMA modes with
``train.overlap_teacher`` (the next step labelled on a second thread or process; its stage times
overlap, so compare the wall step and pairs/s, both measured after the first two steps, while a
labeller process starts; run it with ``--threads 1`` on a 2-core machine). FPFH + RANSAC
registration throughput on the same pairs closes the table.

    python -m bench.perf.training [--quick] [--steps N] [--threads T] [--modes ...]
        [--overlap [thread] [process]] [--config paper] [--set KEY=VALUE ...]

The config is ``--config`` (default: the built-in defaults; ``--config paper``: the paper's
settings) with ``--set`` overrides. Figures: printed, and as JSON in ``--json`` (default
runs/bench/training.json). For the thread counts ``direg train`` picks, see bench.perf.threads.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench.common import (
    TRAIN_STAGES,
    add_config_arg,
    add_json_arg,
    add_set_arg,
    add_threads_arg,
    config_label,
    load_bench_config,
    set_threads,
    write_json,
)
from direg_core.cloud import Scan, ScanPair
from direg_core.config_io import merge, parse_overrides
from direg_core.evaluation.baselines import fpfh_register
from direg_core.training.trainer import Trainer
from direg_core.transforms import apply, invert, se2
from direg_core.voxelize import voxelize_scan

MODES = ["direg", "shared", "teacher_aug", "supervised", "sgp"]
STAGES = TRAIN_STAGES


def radar_like_pairs(n: int, seed: int = 0, detect_prob: float = 0.8) -> list[ScanPair]:
    """Cross-lane pairs along a straight road: guardrail posts every 2 m at +-7 m, poles and
    trees scattered beside it, each reflector seen with ``detect_prob`` (so two scans of a place
    share most returns, as real radar re-detects strong reflectors), 0.1 m range noise, RCS fixed
    per reflector plus 3 dB scan-to-scan fluctuation (FINDINGS), 10 % clutter. ~240 returns/scan."""
    rng = np.random.default_rng(seed)
    length = 4.0 * n + 80
    posts = np.arange(-40, length, 2.0)
    rails = np.concatenate(
        [
            np.stack([posts, np.full_like(posts, -7.0)], 1),
            np.stack([posts + 1.0, np.full_like(posts, 7.0)], 1),
        ]
    )
    m = int(0.05 * length * 50)
    objects = np.stack(
        [rng.uniform(-40, length, m), rng.choice([-1, 1], m) * rng.uniform(9, 25, m)], 1
    )
    world = np.vstack([rails, objects])
    world = np.hstack([world, np.zeros((len(world), 1))])
    rcs = np.r_[rng.uniform(5, 15, len(rails)), rng.uniform(-5, 25, len(objects))]

    def scan(T_map: np.ndarray) -> Scan:
        near = np.flatnonzero(
            (np.linalg.norm(world[:, :2] - T_map[:2, 3], axis=1) < 40)
            & (rng.random(len(world)) < detect_prob)
        )
        noise = np.c_[rng.normal(0, 0.1, (len(near), 2)), np.zeros(len(near))]
        pts = apply(invert(T_map), world[near]) + noise
        k = len(near) // 10
        clutter = np.c_[rng.uniform(-40, 40, (k, 2)), np.zeros(k)]
        feats = np.r_[rcs[near] + rng.normal(0, 3, len(near)), rng.uniform(-10, 10, k)]
        return Scan(
            points=np.vstack([pts, clutter]),
            features=feats[:, None].astype(np.float32),
            feature_names=("rcs",),
        )

    pairs = []
    for k in range(n):
        Ts = se2(4.0 * k, -2.0, rng.normal(0, 0.05))
        Tt = se2(4.0 * k + rng.uniform(-4, 4), 2.0, rng.normal(0, 0.05))
        T_gt = invert(Tt) @ Ts
        prior = se2(rng.normal(0, 1), rng.normal(0, 1), np.radians(rng.normal(0, 3))) @ T_gt
        pairs.append(ScanPair(scan(Ts), scan(Tt), prior, T_gt, f"bench{k}"))
    return pairs


def bench_mode(
    mode: str,
    train: list[ScanPair],
    val: list[ScanPair],
    steps: int,
    out: Path,
    overlap: str | None = None,
    overrides: dict | None = None,
    config: str | Path | None = None,
) -> dict:
    """One short fit; ``overlap``: the overlapped teacher's worker ("thread" / "process");
    ``overrides``: options over ``config`` (``--set``; ``config`` None: the built-in defaults)."""
    cfg = load_bench_config(
        config,
        merge(
            overrides or {},
            {
                "train": {
                    "mode": mode,
                    "max_steps": steps,
                    "overlap_teacher": overlap is not None,
                    "overlap_worker": overlap or "process",
                    "val_pairs": len(val),
                    "val_every_steps": 10**6,
                    "checkpoint_every_steps": 10**6,
                    "sgp_every_epochs": 1000,
                    # Throughput, not accuracy: every SGP label passes the verifier, so steps train.
                    "sgp_min_fitness": 0.0,
                }
            },
        ),
    )
    torch.manual_seed(0)
    name = f"{mode}+overlap({overlap})" if overlap else mode
    tr = Trainer(cfg, train, val, out / name)
    # Wall time per step after the first two (a labeller process starts during those).
    walls: list[float] = []
    real_step = tr._train_step

    def timed_step(**kw):
        t0 = time.perf_counter()
        out = real_step(**kw)
        walls.append(time.perf_counter() - t0)
        return out

    tr._train_step = timed_step
    res = tr.fit(progress=False)
    labels = [r for r in tr.log.read() if r["kind"] == "labels"]
    t = res.timings
    teacher_parts = sum(t.get(k, 0.0) for k in ("teacher_net", "teacher_nn", "teacher_ransac"))
    step_s = sum(t.get(k, 0.0) for k in ("data", "teacher", "student_fwd_loss", "backward_ema"))
    usable = [r["usable_labels"] for r in tr.log.read() if r["kind"] == "train"]
    steady = float(np.mean(walls[2:])) if len(walls) > 2 else float(np.mean(walls))
    return {
        "mode": name,
        "pairs_per_s": cfg.train.batch_size / steady,
        "steps": res.steps,
        "pairs_per_s_with_startup": res.pairs_per_s,
        "wall_step_ms": 1000 * steady,
        "label_wait_ms": 1000 * t.get("label_wait", 0.0),
        "usable_labels": float(np.mean(usable)) if usable else float("nan"),
        "ms": {k: 1000 * t.get(k, 0.0) for k, _ in STAGES},
        "teacher_other_ms": 1000 * (t.get("teacher", 0.0) - teacher_parts),
        "step_ms": 1000 * step_s,
        "label_round_s": labels[0]["time_s"] if labels else None,
    }


def bench_fpfh(pairs: list[ScanPair], config: str | Path | None = None) -> float:
    cfg = load_bench_config(config)
    t0 = time.perf_counter()
    for p in pairs:
        sv, tv = voxelize_scan(p.source, cfg.voxel, p.T_prior), voxelize_scan(p.target, cfg.voxel)
        fpfh_register(sv.points, tv.points, 2, cfg.voxel.voxel_size, cfg.ransac, cfg.icp)
    return len(pairs) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="3 steps per mode, 16 training pairs")
    ap.add_argument("--steps", type=int, default=20)
    add_threads_arg(ap, default=2)
    ap.add_argument("--modes", nargs="+", default=MODES, choices=MODES)
    ap.add_argument(
        "--overlap",
        nargs="*",
        choices=["thread", "process"],
        default=None,
        help="also run direg and teacher_aug with train.overlap_teacher on these "
        "workers (no value: both)",
    )
    add_set_arg(ap, "override an option of --config, e.g. --set matching.top_k=1")
    add_config_arg(ap)
    add_json_arg(ap, "training")
    args = ap.parse_args()
    overrides = parse_overrides(args.set)
    set_threads(args.threads)
    steps = 3 if args.quick else args.steps
    train = radar_like_pairs(8 * steps if not args.quick else 24, seed=0)
    val = radar_like_pairs(4, seed=1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for mode in args.modes:
            rows.append(
                bench_mode(
                    mode, train, val, steps, Path(tmp), overrides=overrides, config=args.config
                )
            )
            if args.overlap is not None and mode in ("direg", "teacher_aug"):
                for worker in args.overlap or ["thread", "process"]:
                    rows.append(
                        bench_mode(
                            mode,
                            train,
                            val,
                            steps,
                            Path(tmp),
                            overlap=worker,
                            overrides=overrides,
                            config=args.config,
                        )
                    )
    fpfh = bench_fpfh(train[:16], args.config)
    vox_cfg = load_bench_config(args.config).voxel
    vox = [len(voxelize_scan(p.source, vox_cfg)) for p in train]
    print(
        f"device cpu, torch threads {args.threads}, batch 8, {steps} steps/mode, "
        f"{config_label(args.config)}{' ' + ' '.join(args.set) if args.set else ''}, "
        f"{np.mean(vox):.0f} voxels/scan (0.5 m), per-step means in ms"
    )
    print(
        f"{'mode':<26}{'pairs/s':>8}"
        + "".join(f"{name:>17}" for _, name in STAGES)
        + f"{'teacher other':>15}{'stages':>9}{'label wait':>12}{'wall step':>11}{'labels ok':>11}"
    )
    for r in rows:
        print(
            f"{r['mode']:<26}{r['pairs_per_s']:>8.2f}"
            + "".join(f"{r['ms'][k]:>17.1f}" for k, _ in STAGES)
            + f"{r['teacher_other_ms']:>15.1f}{r['step_ms']:>9.1f}{r['label_wait_ms']:>12.1f}"
            + f"{r['wall_step_ms']:>11.1f}{r['usable_labels']:>11.2f}"
            + (f"   (+ FPFH label round {r['label_round_s']:.2f} s)" if r["label_round_s"] else "")
        )
    print(f"{'FPFH+RANSAC':<26}{fpfh:>8.2f}  registrations/s on the same pairs (no training)")
    write_json(
        args,
        {"rows": rows, "fpfh_pairs_per_s": fpfh},
        config=config_label(args.config),
        steps_per_mode=steps,
        voxels_per_scan=float(np.mean(vox)),
    )


if __name__ == "__main__":
    main()
