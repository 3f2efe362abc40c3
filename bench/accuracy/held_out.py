"""Checkpoints on test pairs that no option was chosen on.

``bench.accuracy.core_table`` scores every row on the same 200 test pairs of the default world,
and options (rival negatives, their weight) were chosen by the RR there: a ground-truth choice, at
risk of fitting those 200 pairs. This scores checkpoints on ``--pairs`` *other* test pairs of the
same world, disjoint from them (``bench.common.test_pairs(held_out=True)``), registered with the
``--config`` protocol exactly as the table's rows are (default: the built-in defaults, as the
table's; ``--config paper``: the paper's settings). Each row names its checkpoint's step.
``--table`` also scores the table's 200 pairs, their rotated copies and RANSAC + ICP, as the core
table scores a run (``bench.common.score``), for checkpoints trained outside it.

    python -m bench.accuracy.held_out --checkpoint runs/a/best.pt runs/b/best.pt [--pairs 500]
        [--table] [--set registrar.views=3]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bench.common import (
    TABLE_PAIRS,
    add_config_arg,
    add_json_arg,
    add_set_arg,
    add_threads_arg,
    checkpoint_step,
    config_label,
    load_bench_config,
    protocol_model,
    rotated_copy,
    score,
    set_threads,
    test_pairs,
    write_json,
)
from direg_core.config_io import parse_overrides
from direg_core.evaluation.evaluate import evaluate, learned_method
from direg_core.evaluation.metrics import format_table
from direg_core.registrar import Registrar


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--checkpoint", type=Path, nargs="+", required=True, help="trained models to score"
    )
    ap.add_argument("--pairs", type=int, default=500, help="held-out test pairs")
    ap.add_argument(
        "--table", action="store_true", help="also the table's pairs, rotated and with ICP"
    )
    add_threads_arg(ap)
    add_config_arg(ap)
    add_set_arg(ap, "a registration option for every checkpoint: --set registrar.views=3")
    add_json_arg(ap, "held_out")
    args = ap.parse_args()
    set_threads(args.threads)
    cfg = load_bench_config(args.config, parse_overrides(args.set))
    splits, pairs = test_pairs(cfg, args.pairs, held_out=True)
    print(
        f"{len(pairs)} test pairs, disjoint from the table's {TABLE_PAIRS} "
        f"(of {len(splits['test'])})",
        flush=True,
    )
    rows = {}
    for ck in args.checkpoint:
        c, net = protocol_model(ck, cfg)
        row, _ = evaluate(learned_method(Registrar(c, net)), pairs, c, str(ck))
        rows[str(ck)] = {**row, "steps": checkpoint_step(ck)}
    print(format_table(rows))
    table: dict[str, dict] = {}
    if args.table:
        _, on = test_pairs(cfg, TABLE_PAIRS)
        rot = rotated_copy(on, seed=1)
        table = {
            str(ck): {**score(ck, on, rot, cfg), "steps": checkpoint_step(ck)}
            for ck in args.checkpoint
        }
        print(f"\nthe table's {len(on)} pairs (RR rotated: the same pairs, each source rotated)")
        print(format_table(table))
    write_json(
        args, rows, config=config_label(args.config), overrides=args.set, pairs=len(pairs),
        table=table,
    )  # fmt: skip


if __name__ == "__main__":
    main()
