"""Timings of the pure-torch sparse conv and the ResUNet on CPU (or --device cuda).

    python -m bench.perf.sparse_conv [--quick] [--threads N] [--device cpu]

Clouds: a real 3DMatch fragment (../shared/data, redkitchen cloud_bin_21) cropped to the 20k
voxels nearest its centre at 2.5 cm, and a real Oxford radar scan voxelised to ~500 2-D voxels;
synthetic stand-ins where the data folder is absent. Prints the median and min wall time and the
min process CPU time of N runs, in ms (the CPU time of a 1-thread run discounts other tenants);
as JSON too in ``--json`` (default runs/bench/sparse_conv.json).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from bench.common import SHARED_DATA, add_json_arg, add_threads_arg, set_threads, write_json
from direg_core.config import DiregConfig
from direg_core.model import build_model
from direg_core.sparse import SparseConv, SparseTensor, batch_voxels
from direg_core.voxelize import Voxels, voxelize_points

DATA = SHARED_DATA


def cloud_3d(n_voxels: int = 20000) -> tuple[Voxels, str]:
    """~n_voxels 3-D voxels of a real indoor fragment (synthetic room walls where absent)."""
    f = DATA / "3dmatch_demo_pairs" / "predator_redkitchen_21_34" / "cloud_bin_21.npy"
    if f.is_file():
        p = np.load(f).astype(np.float64)
        p = p[np.argsort(np.linalg.norm(p - p.mean(0), axis=1))[:n_voxels]]
        src = "3DMatch redkitchen cloud_bin_21 @ 2.5 cm"
    else:
        rng = np.random.default_rng(0)
        side = np.sqrt(n_voxels / 5) * 0.025
        walls = [
            np.insert(rng.uniform(0, side, (n_voxels * 3, 2)), ax, off, axis=1)
            for ax, off in [(0, 0.0), (1, 0.0), (2, 0.0), (0, side), (1, side)]
        ]
        p = np.concatenate(walls)
        src = "synthetic room @ 2.5 cm"
    v = voxelize_points(p, np.ones((len(p), 1), np.float32), 0.025)
    return v, src


def cloud_2d(target: int = 500) -> tuple[Voxels, str]:
    """A ~target-voxel 2-D radar cloud (Oxford Navtech scan; synthetic ring where absent)."""
    f = DATA / "oxford_radar_robotcar_tiny" / "derived" / "kstrongest_k12_z60.npz"
    if f.is_file():
        with np.load(f) as z:
            p = z[sorted(z.keys())[0]][:, :2].astype(np.float64)
        src = "Oxford radar scan"
    else:
        rng = np.random.default_rng(1)
        a, r = rng.uniform(0, 2 * np.pi, 4000), rng.uniform(5, 150, 4000)
        p = np.stack([r * np.cos(a), r * np.sin(a)], 1)
        src = "synthetic radar"
    for vs in np.linspace(0.5, 4.0, 36):  # the voxel size giving about `target` voxels
        v = voxelize_points(p, np.ones((len(p), 1), np.float32), float(vs))
        if len(v) <= target:
            return v, f"{src} @ {vs:.1f} m"
    return v, src


def timed(fn: Callable[[], object], reps: int, device: str) -> tuple[float, float, float]:
    """(median wall, min wall, min process CPU) ms over reps runs after one warm-up.

    The CPU time of a one-thread run is what it costs without the other tenants of a shared
    machine (their time slices do not count); wall time is what a user waits.
    """
    fn()
    wall, cpu = [], []
    for _ in range(reps):
        if device == "cuda":
            torch.cuda.synchronize()
        t, c = time.perf_counter(), time.process_time()
        fn()
        if device == "cuda":
            torch.cuda.synchronize()
        wall.append((time.perf_counter() - t) * 1e3)
        cpu.append((time.process_time() - c) * 1e3)
    return statistics.median(wall), min(wall), min(cpu)


def fmt(name: str, t: tuple[float, ...]) -> str:
    return f"{name:58s} {t[0]:8.1f} ms wall (min {t[1]:.1f}, cpu {t[2]:.1f})"


def as_row(name: str, t: tuple[float, ...]) -> dict:
    """The JSON form of one timing (ms)."""
    return {"case": name.strip(), "wall_ms_median": t[0], "wall_ms_min": t[1], "cpu_ms_min": t[2]}


def bench_conv(v: Voxels, reps: int, device: str, method: str) -> list[dict]:
    """One 32 -> 64 3^3 submanifold conv: forward, backward, and the kernel-map build."""
    base = batch_voxels([v], device)
    feats = torch.randn(len(base), 32, device=device)
    conv = SparseConv(32, 64, 3, dim=3, method=method).to(device)

    def fresh() -> SparseTensor:  # a new cache: the kernel map is rebuilt
        return batch_voxels([v], device)

    def map_build() -> None:
        conv.kernel_map(fresh())

    x = SparseTensor(base.coords, feats, 1, base.cache)
    conv(x)  # the map is cached on base.cache from here on
    x_grad = SparseTensor(base.coords, feats.clone().requires_grad_(True), 1, base.cache)
    grad = torch.randn(len(base), 64, device=device)

    def fwd() -> None:
        with torch.no_grad():
            conv(x)

    def fwd_bwd() -> None:
        conv(x_grad).feats.backward(grad)

    kmap, _ = conv.kernel_map(x)
    t_f, t_fb = timed(fwd, reps, device), timed(fwd_bwd, reps, device)
    head = (
        f"conv 32->64 3^3, {len(base)} voxels, {kmap.num_pairs / len(base):.1f} neighbours/voxel, "
        f"method={method}"
    )
    print(head)
    rows = []
    for name, t in (
        ("kernel map build (3^3, fresh cache)", timed(map_build, reps, device)),
        ("forward (cached map)", t_f),
        ("backward (fwd+bwd minus fwd)", tuple(b - f for b, f in zip(t_fb, t_f))),
    ):
        print(fmt("  " + name, t))
        rows.append({**as_row(f"{head}: {name}", t), "method": method})
    return rows


def bench_resunet(
    v: Voxels, dim: int, reps: int, device: str, train: bool, batch: int = 1
) -> tuple[str, dict]:
    cfg = DiregConfig()
    cfg.voxel.dim = dim
    cfg.voxel.feature_fields = []
    cfg.voxel.feature_offset, cfg.voxel.feature_scale = [], []
    model = build_model(cfg).to(device)
    model.train(train)

    def fwd() -> None:
        x = batch_voxels([v] * batch, device)  # fresh cache: kernel maps are built inside
        if train:
            model(x).sum().backward()
        else:
            with torch.no_grad():
                model(x)

    what = "forward+backward (train)" if train else "forward (eval, no grad)"
    name, t = f"ResUNet {dim}-D {batch}x{len(v)} voxels, {what}", timed(fwd, reps, device)
    return fmt(name, t), as_row(name, t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions, fewer cases")
    add_threads_arg(ap, help="torch intra-op threads (default 1)")
    ap.add_argument("--device", default="cpu")
    add_json_arg(ap, "sparse_conv")
    args = ap.parse_args()
    set_threads(args.threads)
    torch.manual_seed(0)
    reps = 3 if args.quick else 7
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"torch {torch.__version__}, device {args.device}, threads {torch.get_num_threads()}, "
        f"load average {load:.1f} on {os.cpu_count()} cores"
    )
    v3, src3 = cloud_3d()
    v2, src2 = cloud_2d()
    print(f"3-D cloud: {src3}, {len(v3)} voxels; 2-D cloud: {src2}, {len(v2)} voxels")
    rows = bench_conv(v3, reps, args.device, "gather")
    if not args.quick:
        rows += bench_conv(v3, reps, args.device, "im2col")
    cases = [(v2, 2, reps, False, 1), (v3, 3, reps, False, 1)]
    if not args.quick:
        cases += [
            (v2, 2, reps, False, 16),
            (v2, 2, reps, True, 16),
            (v3, 3, max(1, reps // 2), True, 1),
        ]
    for v, dim, n, train, batch in cases:
        line, row = bench_resunet(v, dim, n, args.device, train=train, batch=batch)
        print(line, flush=True)
        rows.append(row)
    write_json(
        args,
        rows,
        reps=reps,
        load_average=load,
        clouds={
            "3d": {"source": src3, "voxels": len(v3)},
            "2d": {"source": src2, "voxels": len(v2)},
        },
    )


if __name__ == "__main__":
    main()
