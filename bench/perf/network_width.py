"""Where the network's time goes on one core: arithmetic by level and width, against per-op cost.

The default world's table pairs (``bench.common.test_pairs``), voxelised as the Registrar does,
go through the ResUNet (both clouds of a pair in one batched forward, as ``register_many`` does)
with FCGF's widths, the default ones and narrower ones. Per variant: the median pair forward (ms,
one thread, untrained weights: the cost does not depend on them), the GEMM work of the per-tap
matrix products (MFLOP per pair, from the profiler's shapes), the share of that work at each
stride, and the time an ideal GEMM rate would need for it (the rate is measured here on a matrix
product of the same size class). What a pair costs beyond that is per-op overhead (gathers,
scatters, BN, dispatch).

    python -m bench.perf.network_width [--pairs 40] [--threads 1]

Figures: printed, and as JSON in ``--json`` (default runs/bench/network_width.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections import defaultdict
from typing import Any

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

from bench.common import (
    add_json_arg,
    add_threads_arg,
    markdown_table,
    set_threads,
    test_pairs,
    write_json,
)
from direg_core.config import DiregConfig
from direg_core.model import build_model
from direg_core.model.features import extract_features
from direg_core.registrar import Registrar

# (encoder, decoder) channels, widest first: FCGF's (config/wide.yaml), two steps down to the
# default (config.py: ModelConfig), and one narrower still.
WIDTHS = [
    ([32, 64, 128, 256], [64, 64, 64, 128]),
    ([32, 64, 128, 128], [64, 64, 64, 128]),
    ([32, 64, 64, 128], [64, 64, 64, 64]),
    ([32, 32, 64, 64], [32, 32, 64, 64]),
]


def gemm_rate() -> float:
    """GFLOP/s of one thread on a (64 x 128) @ (128 x 128) product, the size of a coarse tap."""
    a, b = torch.randn(64, 128), torch.randn(128, 128)
    for _ in range(50):
        a @ b
    n = 2000
    t = time.perf_counter()
    for _ in range(n):
        a @ b
    return 2 * 64 * 128 * 128 * n / (time.perf_counter() - t) / 1e9


def _mflop_by_inner(model: torch.nn.Module, clouds: list[Any]) -> dict[int, float]:
    """MFLOP of the forward's matrix products, keyed by their inner size: the input channels of
    a per-tap product, taps x input channels of an im2col one (25: conv1's 5x5 taps x 1)."""
    out: dict[int, float] = defaultdict(float)
    with (
        torch.inference_mode(),
        profile(activities=[ProfilerActivity.CPU], record_shapes=True) as p,
    ):
        extract_features(model, clouds, "cpu")
    for e in p.events():
        if e.name == "aten::mm" and e.input_shapes and len(e.input_shapes[0]) == 2:
            (m, k), (_, n) = e.input_shapes[0], e.input_shapes[1]
            out[k] += 2 * m * k * n / 1e6
    return dict(out)


def measure(pairs: list[Any], enc: list[int], dec: list[int], rate: float) -> dict[str, Any]:
    cfg0 = DiregConfig()
    model_cfg = dataclasses.replace(cfg0.model, encoder_channels=enc, decoder_channels=dec)
    cfg = dataclasses.replace(cfg0, model=model_cfg)
    model = build_model(cfg).eval()
    reg = Registrar(cfg, model, "cpu")
    voxels = [reg.voxelize_pair(p) for p in pairs]
    with torch.inference_mode():
        for sv, tv in voxels[:3]:
            extract_features(model, [sv, tv], "cpu")
        times = []
        for sv, tv in voxels:
            t = time.perf_counter()
            extract_features(model, [sv, tv], "cpu")
            times.append((time.perf_counter() - t) * 1e3)
    work = [_mflop_by_inner(model, [sv, tv]) for sv, tv in voxels[:10]]
    total = float(np.mean([sum(w.values()) for w in work]))
    by_inner: dict[int, float] = defaultdict(float)
    for w in work:
        for k, v in w.items():
            by_inner[k] += v / len(work)
    return {
        "encoder": enc,
        "decoder": dec,
        "params": sum(p.numel() for p in model.parameters()),
        "pair_forward_ms": float(np.median(times)),
        "mflop_per_pair": total,
        "gemm_ms_at_rate": total / rate,
        "mflop_by_inner_size": {str(k): round(v, 2) for k, v in sorted(by_inner.items())},
        "voxels_per_cloud": float(np.median([len(v) for sv_tv in voxels for v in sv_tv])),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--pairs", type=int, default=40)
    add_threads_arg(ap)
    add_json_arg(ap, "network_width")
    args = ap.parse_args()
    set_threads(args.threads)
    _, pairs = test_pairs(DiregConfig(), args.pairs)
    rate = gemm_rate()
    rows = [measure(pairs, enc, dec, rate) for enc, dec in WIDTHS]
    print(
        f"\none thread; GEMM rate on a 64x128x128 product: {rate:.1f} GFLOP/s; "
        f"median voxels per cloud: {rows[0]['voxels_per_cloud']:.0f}\n"
    )
    print(
        markdown_table(
            [
                "encoder",
                "decoder",
                "params",
                "pair forward (ms)",
                "MFLOP / pair",
                "GEMM time at that rate (ms)",
                "rest (ms)",
            ],
            [
                [
                    r["encoder"],
                    r["decoder"],
                    f"{r['params']:,}",
                    f"{r['pair_forward_ms']:.2f}",
                    f"{r['mflop_per_pair']:.0f}",
                    f"{r['gemm_ms_at_rate']:.2f}",
                    f"{r['pair_forward_ms'] - r['gemm_ms_at_rate']:.2f}",
                ]
                for r in rows
            ],
        )
    )
    print(
        "\nMFLOP per pair by the products' inner size (input channels; taps x channels "
        "for im2col), FCGF's widths:",
        rows[0]["mflop_by_inner_size"],
    )
    write_json(args, {"gemm_gflops": rate, "widths": rows})


if __name__ == "__main__":
    main()
