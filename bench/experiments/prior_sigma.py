"""RR by the RANSAC position prior's sigma (``ransac.prior_sigma_m``), inference only.

Each checkpoint (and, with ``--fpfh``, FPFH + RANSAC) registers the table's 200 test pairs of the
default world, their rotated copies and ``--held-out`` other test pairs (disjoint from them) with
the ``--config`` protocol (default: the built-in defaults; ``--config paper``: the paper's
settings), once per sigma: 0 is the paper's inlier count alone; the defaults' 4.0 m is the
simulated GNSS error (relative, per axis). The rotated copies keep the prior while the source turns
about its sensor, so a prior that scored the heading would fail them. Rows name the checkpoint's
step.

    python -m bench.experiments.prior_sigma --checkpoint runs/a/direg/best.pt --sigmas 0 2 3 4 6 8
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from bench.common import (
    TABLE_PAIRS,
    add_config_arg,
    add_json_arg,
    add_threads_arg,
    checkpoint_step,
    config_label,
    load_bench_config,
    protocol_model,
    rotated_copy,
    set_threads,
    test_pairs,
    write_json,
)
from direg_core.config import DiregConfig
from direg_core.evaluation.evaluate import Method, evaluate, fpfh_method, learned_method
from direg_core.evaluation.metrics import format_table
from direg_core.registrar import Registrar


def with_sigma(cfg: DiregConfig, sigma: float) -> DiregConfig:
    return replace(cfg, ransac=replace(cfg.ransac, prior_sigma_m=sigma))


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--checkpoint", type=Path, nargs="*", default=[], help="trained models to score"
    )
    ap.add_argument("--fpfh", action="store_true", help="also score FPFH + RANSAC")
    ap.add_argument("--sigmas", type=float, nargs="+", default=[0.0, 2.0, 3.0, 4.0, 6.0, 8.0])
    ap.add_argument("--held-out", type=int, default=500, help="held-out test pairs (0: none)")
    add_threads_arg(ap)
    add_config_arg(ap)
    add_json_arg(ap, "prior_sigma")
    args = ap.parse_args()
    if not args.checkpoint and not args.fpfh:
        ap.error("give --checkpoint CKPT... and/or --fpfh")
    set_threads(args.threads)
    cfg = load_bench_config(args.config)
    splits, test = test_pairs(cfg, TABLE_PAIRS)
    rot = rotated_copy(test, seed=1)  # the table's rotated copies
    held = test_pairs(cfg, args.held_out, held_out=True)[1] if args.held_out else []
    print(
        f"{len(test)} table test pairs (+ rotated), {len(held)} held-out (of "
        f"{len(splits['test'])}); sigma in m",
        flush=True,
    )
    models: list[tuple[str, DiregConfig, object]] = [
        (str(ck), *protocol_model(ck, cfg)) for ck in args.checkpoint
    ]
    steps: dict[str, int | None] = {str(ck): checkpoint_step(ck) for ck in args.checkpoint}
    if args.fpfh:
        models.append(("FPFH + RANSAC", cfg, None))
    rows = {}
    for name, c, net in models:
        for sigma in args.sigmas:
            cs = with_sigma(c, sigma)
            method: Method = fpfh_method(cs) if net is None else learned_method(Registrar(cs, net))
            label = f"{name}, sigma {sigma:g}"
            s, _ = evaluate(method, test, cs, label, progress=False)
            r, _ = evaluate(method, rot, cs, label, progress=False)
            row = {"RR (%)": 100 * s["RR"], "RR rotated (%)": 100 * r["RR"]}
            if held:
                h, _ = evaluate(method, held, cs, label, progress=False)
                row[f"RR held-out {len(held)} (%)"] = 100 * h["RR"]
                row[f"RR all {len(test) + len(held)} (%)"] = (
                    100 * (s["RR"] * len(test) + h["RR"] * len(held)) / (len(test) + len(held))
                )
            print(label, " ".join(f"{k} {v:.1f}" for k, v in row.items()), flush=True)
            rows[label] = {**row, "steps": steps.get(name)} if net is not None else row
    print(format_table(rows))
    write_json(
        args, rows, config=config_label(args.config), test_pairs=len(test), held_out_pairs=len(held)
    )


if __name__ == "__main__":
    main()
