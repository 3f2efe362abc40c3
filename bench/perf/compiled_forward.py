"""Does a compiled inference graph pay for the ResUNet's forward? torch.compile against eager.

A radar cloud's forward is per-op bound on one core (``bench.perf.network_width``): ~180 small
matrix products, gathers and scatters a cloud. ``torch.compile`` removes Python dispatch, but it
cannot trace the gather path's taps (a Python list whose slices change with every cloud), so the
bench builds what it can compile: the same network as one flat graph of im2col convolutions
(every conv one gather of its ``neighbour_table`` and one GEMM, BatchNorm folded into the
weights), with the kernel maps' tables as inputs. Per cloud of the default world's first drive
(as ``bench.perf.latency``'s stream), median ms over the clouds, best of ``--rounds`` interleaved
rounds:

- eager, maps built: a fresh batch through the model (what a new scan costs the Registrar);
- eager, maps cached: the same batch again (the forward alone);
- maps: the kernel maps and tables alone, on a fresh batch;
- flat im2col, eager: the flat graph, tables given;
- flat im2col, compiled: ``torch.compile(dynamic=True)`` of it (one graph for every cloud size);
- and on one cloud, repeated: the flat graph eager and compiled for that cloud's shapes only
  (``dynamic=False``; a stream would recompile for every new size).

Each variant's largest difference from the eager model's descriptors is printed too.

    python -m bench.perf.compiled_forward [--clouds 40] [--rounds 3] [--threads 1] [--device cpu]

Figures: printed, and as JSON in ``--json`` (default runs/bench/compiled_forward.json).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import torch
from torch import Tensor

from bench.common import add_json_arg, add_threads_arg, markdown_table, set_threads, write_json
from bench.perf.latency import stream_scans
from direg_core.config import DiregConfig
from direg_core.model import build_model
from direg_core.model.resunet import ResUNet, _Stage
from direg_core.sparse import kernel_map as km
from direg_core.sparse.tensor import CoordinateCache, SparseTensor, batch_voxels
from direg_core.voxelize import Voxels, voxelize_scan

Params = list[tuple[Tensor, Tensor | None]]


def flat_tables(model: ResUNet, cache: CoordinateCache) -> list[Tensor]:
    """Each conv's (n_out, K) neighbour table, in the order ``flat_forward`` applies them (built
    and cached in ``cache`` on first use, as the model's own forward would)."""
    k1 = model.enc1.conv.kernel_size
    tabs = [km.submanifold_map(cache, 1, k1), km.submanifold_map(cache, 1, 3)]
    for s in (1, 2, 4):  # encoder: down to 2s, then the block at 2s
        tabs += [km.strided_map(cache, s, 3, 2), km.submanifold_map(cache, 2 * s, 3)]
    for s in (8, 4, 2):  # decoder: up to s / 2, then the block there
        tabs += [km.transposed_map(cache, s, 3, 2), km.submanifold_map(cache, s // 2, 3)]
    return [m.neighbour_table() for m in tabs]


def flat_params(model: ResUNet) -> Params:
    """(K * Cin, Cout) weights and biases of every conv in ``flat_forward``'s order, each stage's
    BatchNorms folded in (inference: running statistics)."""
    out: Params = []
    with torch.no_grad():
        stages: list[_Stage] = [
            model.enc1,
            model.enc2,
            model.enc3,
            model.enc4,
            model.dec4,
            model.dec3,
            model.dec2,
        ]
        for st in stages:
            out.append(st.norm.folded(st.conv.weight, st.conv.bias))
            out.append(st.block.norm1.folded(st.block.conv1.weight))
            out.append(st.block.norm2.folded(st.block.conv2.weight))
        out.append((model.conv1_tr.weight, None))
        out.append((model.final.weight, model.final.bias))
        return [
            (w.detach().reshape(-1, w.shape[2]).contiguous(), None if b is None else b.detach())
            for w, b in out
        ]


def _conv(x: Tensor, table: Tensor, w: Tensor, b: Tensor | None) -> Tensor:
    cols = torch.cat([x, x.new_zeros((1, x.shape[1]))]).index_select(0, table.view(-1))
    y = cols.view(table.shape[0], -1) @ w
    return y if b is None else y + b


def make_flat_forward(params: Params) -> Callable[[Tensor, list[Tensor]], Tensor]:
    """The ResUNet's inference forward as one graph of tensor ops on (feats, tables)."""

    def stage(x: Tensor, conv_t: Tensor, block_t: Tensor, i: int) -> Tensor:
        y = _conv(x, conv_t, *params[i])
        h = torch.relu(_conv(y, block_t, *params[i + 1]))
        return torch.relu(_conv(h, block_t, *params[i + 2]) + y)

    def forward(feats: Tensor, t: list[Tensor]) -> Tensor:
        s1 = stage(feats, t[0], t[1], 0)
        s2 = stage(s1, t[2], t[3], 3)
        s4 = stage(s2, t[4], t[5], 6)
        s8 = stage(s4, t[6], t[7], 9)
        out = torch.relu(stage(s8, t[8], t[9], 12))
        out = torch.relu(stage(torch.cat([out, s4], 1), t[10], t[11], 15))
        out = torch.relu(stage(torch.cat([out, s2], 1), t[12], t[13], 18))
        out = torch.relu(torch.cat([out, s1], 1) @ params[21][0])
        bias = params[22][1]
        assert bias is not None  # the final conv has one
        return torch.nn.functional.normalize(out @ params[22][0] + bias, dim=1, eps=1e-8)

    return forward


def _timed(fn: Callable[[], Any], device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--clouds", type=int, default=40)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    add_threads_arg(ap)
    add_json_arg(ap, "compiled_forward")
    args = ap.parse_args()
    set_threads(args.threads)
    device = torch.device(args.device)
    cfg = DiregConfig()
    model = build_model(cfg).to(device).eval()
    if not model.normalize_feature:
        raise SystemExit("the flat graph assumes model.normalize_feature (the default)")
    clouds: list[Voxels] = [voxelize_scan(s, cfg.voxel) for s in stream_scans(cfg, args.clouds)]
    flat = make_flat_forward(flat_params(model))
    with torch.inference_mode():
        cached = [batch_voxels([v], device) for v in clouds]
        ref = [model(x) for x in cached]
        tables = [flat_tables(model, x.cache) for x in cached]
        t0 = time.perf_counter()
        compiled = torch.compile(flat, dynamic=True)
        for x, tab in zip(cached[:3], tables[:3]):
            compiled(x.feats, tab)
        compile_s = time.perf_counter() - t0

        def fresh(v: Voxels) -> SparseTensor:
            return batch_voxels([v], device)

        variants: dict[str, Callable[[int], Any]] = {
            "eager, maps built": lambda i: model(fresh(clouds[i])),
            "eager, maps cached": lambda i: model(cached[i]),
            "maps and tables only": lambda i: flat_tables(model, fresh(clouds[i]).cache),
            "flat im2col, eager": lambda i: flat(cached[i].feats, tables[i]),
            "flat im2col, compiled (dynamic)": lambda i: compiled(cached[i].feats, tables[i]),
        }
        errors = {
            "flat im2col, eager": max(
                float((flat(x.feats, t) - r).abs().max()) for x, t, r in zip(cached, tables, ref)
            ),
            "flat im2col, compiled (dynamic)": max(
                float((compiled(x.feats, t) - r).abs().max())
                for x, t, r in zip(cached, tables, ref)
            ),
        }
        best: dict[str, float] = {}
        for _ in range(args.rounds):
            for name, fn in variants.items():
                med = statistics.median(
                    [_timed(partial(fn, i), device) for i in range(len(clouds))]
                )
                best[name] = min(best.get(name, float("inf")), med)
        # One cloud's shapes only: what a graph specialised by size would give.
        one, one_t = cached[len(cached) // 2], tables[len(cached) // 2]
        t0 = time.perf_counter()
        static = torch.compile(flat, dynamic=False)
        static(one.feats, one_t)
        static_s = time.perf_counter() - t0
        single: dict[str, float] = {}
        for name, fn1 in [
            ("eager, maps cached", lambda: model(one)),
            ("flat im2col, eager", lambda: flat(one.feats, one_t)),
            ("flat im2col, compiled (dynamic)", lambda: compiled(one.feats, one_t)),
            ("flat im2col, compiled for this cloud (static)", lambda: static(one.feats, one_t)),
        ]:
            for _ in range(5):
                fn1()
            single[name] = min(
                statistics.median(_timed(fn1, device) for _ in range(30))
                for _ in range(args.rounds)
            )
    voxels = statistics.median(len(v.coords) for v in clouds)
    print(
        f"\n{args.clouds} clouds of the default world's first drive (median {voxels:.0f} voxels), "
        f"{args.device}, {torch.get_num_threads()} thread(s); compile {compile_s:.1f} s "
        f"(dynamic), {static_s:.1f} s (static)\n"
    )
    print(
        markdown_table(
            ["forward of one cloud", "median ms", "max |diff| to the eager model"],
            [[n, f"{v:.2f}", f"{errors[n]:.1e}" if n in errors else "-"] for n, v in best.items()],
        )
    )
    print(f"\none cloud ({len(one.coords)} voxels), repeated:\n")
    print(markdown_table(["forward", "median ms"], [[n, f"{v:.2f}"] for n, v in single.items()]))
    write_json(
        args,
        {
            "per_cloud_ms": best,
            "one_cloud_ms": single,
            "max_abs_diff": errors,
            "compile_s": {"dynamic": compile_s, "static": static_s},
            "voxels_median": voxels,
        },
    )


if __name__ == "__main__":
    main()
