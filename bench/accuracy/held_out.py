"""Checkpoints on test pairs that no option was chosen on.

``bench_core_table.py`` scores every row on the same 200 test pairs of the default world, and
options (rival negatives, their weight) were chosen by the RR there: a ground-truth choice, at
risk of fitting those 200 pairs. This scores checkpoints on ``--pairs`` *other* test pairs of the
same world, disjoint from them (``test_pairs(held_out=True)``), registered with
``config/radar.yaml``'s protocol exactly as the table's rows are.

    python bench/bench_held_out.py --checkpoint runs/a/direg/best.pt runs/b/direg/best.pt [--pairs 500]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from bench_core_table import TABLE_PAIRS, protocol_model, test_pairs  # noqa: E402
from direg_core.config import load_config  # noqa: E402
from direg_core.evaluation.evaluate import evaluate, learned_method  # noqa: E402
from direg_core.evaluation.metrics import format_table  # noqa: E402
from direg_core.registrar import Registrar  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, nargs="+", required=True, help="trained models to score")
    ap.add_argument("--pairs", type=int, default=500, help="held-out test pairs")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_config(REPO / "config" / "radar.yaml")
    splits, pairs = test_pairs(cfg, args.pairs, held_out=True)
    print(f"{len(pairs)} test pairs, disjoint from the table's {TABLE_PAIRS} "
          f"(of {len(splits['test'])})", flush=True)
    rows = {}
    for ck in args.checkpoint:
        c, net = protocol_model(ck, cfg)
        rows[str(ck)], _ = evaluate(learned_method(Registrar(c, net)), pairs, c, str(ck))
    print(format_table(rows))


if __name__ == "__main__":
    main()
