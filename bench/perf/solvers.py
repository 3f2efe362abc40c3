"""Latency of the solver stage: RANSAC 2-D (numpy per pair, torch batched) / 3-D, feature
matching (faiss vs torch), FPFH.

    python -m bench.perf.solvers            # full sizes (~1 min on 2 cores)
    python -m bench.perf.solvers --quick    # smaller matching problem, fewer repeats (~10 s)

Prints median / p95 wall time per call (ms) and the accuracy of the RANSAC runs on their synthetic
problems (80 % outliers), so a speed-up that breaks the solver shows up here too; as JSON too in
``--json`` (default runs/bench/solvers.json).
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np
import torch

from bench.common import add_json_arg, markdown_table, median_p95, set_threads, write_json
from direg_core.config import RansacConfig
from direg_core.evaluation.baselines import fpfh_features
from direg_core.matching import faiss_available, feature_correspondences
from direg_core.solvers import ransac_2d, ransac_3d
from direg_core.solvers.ransac2d_batch import ransac_2d_batch
from direg_core.transforms import (
    from_rt,
    rotation_about_axis,
    rotation_error_deg,
    se2,
    translation_error,
)


def timeit(fn: Callable[[], object], reps: int, warmup: int = 1) -> tuple[float, float, object]:
    """(median ms, p95 ms, last result) of ``fn`` over ``reps`` calls after ``warmup`` calls."""
    out = None
    for _ in range(warmup):
        out = fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        ts.append(1000 * (time.perf_counter() - t0))
    return (*median_p95(ts), out)


def problem(
    rng: np.random.Generator, dim: int, K: int, extent: float, noise: float, outliers: float
):
    if dim == 2:
        T = se2(*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi))
    else:
        T = from_rt(
            rotation_about_axis(rng.normal(size=3), rng.uniform(0, np.pi)), rng.uniform(-1, 1, 3)
        )
    P = rng.uniform(-extent, extent, (K, dim))
    Q = P @ T[:dim, :dim].T + T[:dim, 3] + rng.normal(0, noise, (K, dim))
    m = rng.random(K) < outliers
    Q[m] = rng.uniform(-extent, extent, (int(m.sum()), dim))
    return P, Q, T


def room(rng: np.random.Generator, n: int) -> np.ndarray:
    """n points on a floor and two walls of a 4 m room (a 3DMatch-like fragment)."""
    k = n // 3
    return np.vstack(
        [
            np.c_[rng.uniform(-2, 2, (k, 2)), np.zeros(k)],
            np.c_[rng.uniform(-2, 2, k), np.full(k, 2.0), rng.uniform(0, 2.5, k)],
            np.c_[np.full(k, -2.0), rng.uniform(-2, 2, k), rng.uniform(0, 2.5, k)],
        ]
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller matching sizes, fewer repeats")
    ap.add_argument("--reps", type=int, default=0, help="repeats per measurement (0: by mode)")
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch (and so faiss) threads; 1 by default, as in the tests (0: torch default)",
    )
    add_json_arg(ap, "solvers")
    args = ap.parse_args()
    set_threads(args.threads)
    reps = args.reps or (5 if args.quick else 20)
    rng = np.random.default_rng(0)
    rows: list[tuple[str, float, float, str]] = []

    # RANSAC 2-D: radar setting (5k draws, ~500 NN correspondences, tau = 2 voxels of 0.5 m).
    P, Q, T = problem(rng, 2, 500, 50.0, 0.1, 0.8)
    med, p95, r = timeit(lambda: ransac_2d(P, Q, 1.0, RansacConfig(iterations=5000)), reps)
    rows.append(
        (
            "ransac_2d 5k draws, K=500, 80% out",
            med,
            p95,
            f"RTE {translation_error(r.T, T):.3f} m, RRE {rotation_error_deg(r.T, T):.3f} deg",
        )
    )

    # The batch of a training step (8 pairs: the teacher's nearest-neighbour K ~ 150-400, and
    # inference's top-12 K ~ 1,800, preemptive): numpy pair by pair vs the batched torch solver
    # on every device present (the same poses: test/test_ransac_batch.py).
    for label, sizes in (("teacher, K 150-400", (150, 400)), ("top-12, K 1.2-2.4k", (1200, 2400))):
        batch = []
        for K in rng.integers(*sizes, 8):
            P, Q, _ = problem(rng, 2, int(K), 50.0, 0.1, 0.8)
            batch.append((P, Q, np.zeros(2)))
        cfg = RansacConfig(iterations=5000)
        med, p95, _ = timeit(
            lambda b=batch, c=cfg: [ransac_2d(P, Q, 1.0, c, a) for P, Q, a in b], reps
        )
        rows.append((f"ransac_2d x 8 pairs ({label}), numpy", med, p95, f"{med / 8:.2f} ms/pair"))
        for dev in ["cpu"] + (["cuda"] if torch.cuda.is_available() else []):
            med, p95, _ = timeit(lambda d=dev, b=batch, c=cfg: ransac_2d_batch(b, 1.0, c, d), reps)
            rows.append(
                (
                    f"ransac_2d_batch 8 pairs ({label}), torch {dev}",
                    med,
                    p95,
                    f"{med / 8:.2f} ms/pair",
                )
            )

    # RANSAC 3-D: 3DMatch setting (10k iterations, ~5k correspondences, tau = 2 voxels of 5 cm).
    P, Q, T = problem(rng, 3, 5000, 2.0, 0.01, 0.8)
    med, p95, r = timeit(lambda: ransac_3d(P, Q, 0.1, RansacConfig(iterations=10000)), reps)
    rows.append(
        (
            "ransac_3d 10k iters, K=5000, 80% out",
            med,
            p95,
            f"RTE {translation_error(r.T, T):.3f} m, RRE {rotation_error_deg(r.T, T):.3f} deg",
        )
    )

    # Feature matching, source -> target NN, 32-d L2-normalised features.
    n = 5000 if args.quick else 20000
    fs = rng.normal(size=(n, 32)).astype(np.float32)
    ft = rng.normal(size=(n, 32)).astype(np.float32)
    fs /= np.linalg.norm(fs, axis=1, keepdims=True)
    ft /= np.linalg.norm(ft, axis=1, keepdims=True)
    mreps = max(3, reps // 4)
    res = {}
    for backend in (["faiss"] if faiss_available() else []) + ["torch"]:
        med, p95, res[backend] = timeit(lambda b=backend: feature_correspondences(fs, ft, b), mreps)
        rows.append((f"match {backend} {n}x{n} 32-d", med, p95, ""))
    if len(res) == 2:
        agree = float(np.mean(res["faiss"][:, 1] == res["torch"][:, 1]))
        rows[-1] = rows[-1][:3] + (f"agrees with faiss on {100 * agree:.2f}% rows",)

    # FPFH features: a 3-D fragment at 5 cm voxels and a 2-D radar scan at 0.5 m voxels.
    pts3 = room(rng, 3000 if args.quick else 10000)
    med, p95, _ = timeit(lambda: fpfh_features(pts3, 0.05, 3), reps)
    rows.append((f"fpfh_features 3-D, N={len(pts3)}, voxel 5 cm", med, p95, ""))
    pts2 = np.vstack(
        [
            np.c_[rng.uniform(-40, 40, 250), np.full(250, -6.0)],
            np.c_[rng.uniform(-40, 40, 250), np.full(250, 7.0)],
        ]
    ) + rng.normal(0, 0.1, (500, 2))
    med, p95, _ = timeit(lambda: fpfh_features(pts2, 0.5, 2), reps)
    rows.append(("fpfh_features 2-D, N=500, voxel 0.5 m", med, p95, ""))

    print(
        f"# bench.perf.solvers ({'quick' if args.quick else 'full'}, {reps} reps; "
        f"{os.cpu_count()} CPUs, "
        f"torch/faiss threads {torch.get_num_threads()}, load average {os.getloadavg()[0]:.2f})"
    )
    print(
        markdown_table(
            ["case", "median (ms)", "p95 (ms)", "note"],
            [(name, f"{med:.1f}", f"{p95:.1f}", note) for name, med, p95, note in rows],
        )
    )
    write_json(
        args,
        [
            {"case": name, "median_ms": med, "p95_ms": p95, "note": note}
            for name, med, p95, note in rows
        ],
        reps=reps,
    )


if __name__ == "__main__":
    main()
