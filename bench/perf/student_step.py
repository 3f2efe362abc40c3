"""The student's half of a training step on one core: where its time goes, and what one forward
for sources and targets saves.

Batches of the default world's training pairs (``direg_core.sources.training_pairs``), each pair
augmented and voxelised as the trainer does (``PairData.student_pair``), go through the default
network in train mode, forward and backward of a loss over every output row. Per step of
``--batch`` pairs it reports, interleaving the variants batch by batch so that a drift of the
machine's speed hits both:

- ``two forwards``: sources, then targets (FCGF's trainer, and this project's before the
  ``norm_groups`` change);
- ``one forward``: both sides in one batch, BatchNorm per side (``norm_groups``), as
  ``student_step`` runs it now.

Beside them: the GEMM work of the step's matrix products (forward and backward, MFLOP, from the
profiler's shapes), and the time it needs at the GEMM rate measured here
(``bench.perf.network_width``'s product): what no per-op change can remove.

    python -m bench.perf.student_step [--batches 6] [--reps 4] [--batch 8] [--threads 1]

Figures: printed, and as JSON in ``--json`` (default runs/bench/student_step.json).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

from bench.common import add_json_arg, add_threads_arg, markdown_table, set_threads, write_json
from bench.perf.network_width import gemm_rate
from direg_core.config import DiregConfig
from direg_core.model import build_model, extract_features
from direg_core.sources import training_pairs
from direg_core.training.data import PairData, pair_rng
from direg_core.voxelize import Voxels

Batch = tuple[list[Voxels], list[Voxels]]


def student_batches(cfg: DiregConfig, n: int, batch: int) -> list[Batch]:
    """``n`` batches of ``batch`` augmented training pairs (sources, targets), as the trainer's."""
    pairs = training_pairs(cfg)["train"]
    data = PairData(pairs, cfg)
    order = np.random.default_rng(0).permutation(len(pairs))[: n * batch]
    out = []
    for b in range(n):
        sp = [data.student_pair(int(i), pair_rng(0, b, k)) for k, i in enumerate(order[b::n])]
        out.append(([s.source for s in sp], [s.target for s in sp]))
    return out


def two_forwards(model: torch.nn.Module, b: Batch) -> None:
    f0 = torch.cat(extract_features(model, b[0], "cpu", grad=True))
    f1 = torch.cat(extract_features(model, b[1], "cpu", grad=True))
    (f0.sum() + f1.sum()).backward()


def one_forward(model: torch.nn.Module, b: Batch) -> None:
    feats = extract_features(model, b[0] + b[1], "cpu", grad=True, norm_groups=(len(b[0]),) * 2)
    torch.cat(feats).sum().backward()


def gemm_mflop(model: torch.nn.Module, b: Batch) -> float:
    """MFLOP of the matrix products of one step (forward and backward)."""
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as p:
        one_forward(model, b)
    total = 0.0
    for e in p.events():
        if e.name == "aten::mm" and e.input_shapes and len(e.input_shapes[0]) == 2:
            (m, k), (_, n) = e.input_shapes[0], e.input_shapes[1]
            total += 2 * m * k * n / 1e6
    return total


def timed(
    variants: dict[str, Callable[[torch.nn.Module, Batch], None]],
    model: torch.nn.Module,
    batches: Sequence[Batch],
    reps: int,
) -> dict[str, list[float]]:
    """Wall ms per step of each variant, interleaved batch by batch."""
    for f in variants.values():
        f(model, batches[0])  # warm-up: first-call allocations
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(reps):
        for b in batches:
            for name, f in variants.items():
                model.zero_grad(set_to_none=True)
                t = time.perf_counter()
                f(model, b)
                times[name].append((time.perf_counter() - t) * 1e3)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--batches", type=int, default=6)
    ap.add_argument("--reps", type=int, default=4)
    ap.add_argument("--batch", type=int, default=8, help="pairs per step (train.batch_size)")
    add_threads_arg(ap)
    add_json_arg(ap, "student_step")
    args = ap.parse_args()
    set_threads(args.threads)
    cfg = DiregConfig()
    batches = student_batches(cfg, args.batches, args.batch)
    model = build_model(cfg).train()
    rate = gemm_rate()
    mflop = float(np.mean([gemm_mflop(model, b) for b in batches]))
    variants = {"two forwards": two_forwards, "one forward": one_forward}
    times = timed(variants, model, batches, args.reps)
    floor = mflop / rate
    voxels = float(np.mean([len(v) for b in batches for side in b for v in side]))
    print(
        f"\n{args.threads} thread(s); {args.batch} pairs per step, {voxels:.0f} voxels per cloud; "
        f"GEMM rate {rate:.1f} GFLOP/s; the step's matrix products: {mflop:.0f} MFLOP, "
        f"{floor:.0f} ms at that rate\n"
    )
    rows = []
    for name, t in times.items():
        med = float(np.median(t))
        rows.append([name, f"{med:.0f}", f"{min(t):.0f}", f"{floor:.0f}", f"{med - floor:.0f}"])
    print(
        markdown_table(
            [
                "student forward + backward",
                "median (ms)",
                "min (ms)",
                "GEMM at rate (ms)",
                "rest (ms)",
            ],
            rows,
        )
    )
    write_json(
        args,
        {
            "gemm_gflops": rate,
            "gemm_mflop_per_step": mflop,
            "voxels_per_cloud": voxels,
            "ms": {k: {"median": float(np.median(v)), "min": min(v)} for k, v in times.items()},
        },
    )


if __name__ == "__main__":
    main()
