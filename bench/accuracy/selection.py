"""Which training run to keep, without ground truth: forward-backward agreement against val FMR.

Options of a run (rival weight, schedule) cannot be chosen by the test RR without using ground
truth. For each checkpoint this prints two unsupervised criteria on the default world's
*validation* pairs, beside the test RR they should predict (ground truth, the table's 200 pairs,
``bench_core_table.score``, cached beside each checkpoint):

- the forward-backward agreement (``direg_core.evaluation.agreement``) of ``--val-pairs`` val
  pairs, registered with ``config/radar.yaml``'s protocol, within the RR thresholds;
- the val FMR under the teacher's poses that the trainer selected the checkpoint by
  (``done.json``'s ``best_fmr``).

and the Spearman rank correlation of each with the test RR over the checkpoints given.

    python bench/bench_selection.py --checkpoint runs/a/direg/best.pt runs/b/direg/best.pt ...
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from scipy.stats import spearmanr
from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from bench_core_table import (TABLE_PAIRS, protocol_model, rotated_copy, sample_pairs, score,  # noqa: E402
                              test_pairs)
from direg_core.config import load_config  # noqa: E402
from direg_core.evaluation.agreement import forward_backward_agreement  # noqa: E402
from direg_core.evaluation.metrics import format_table  # noqa: E402
from direg_core.registrar import Registrar  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, nargs="+", required=True,
                    help="best.pt of trained runs (done.json beside each)")
    ap.add_argument("--val-pairs", type=int, default=200, help="validation pairs for the agreement")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_config(REPO / "config" / "radar.yaml")
    splits, test = test_pairs(cfg, TABLE_PAIRS)
    test_rot = rotated_copy(test, seed=1)
    val = sample_pairs(splits["val"], args.val_pairs, seed=0)
    max_m, max_deg = cfg.eval.rte_threshold, cfg.eval.rre_threshold_deg
    print(f"{len(val)} val pairs (agreement within {max_m:g} m / {max_deg:g} deg), "
          f"{len(test)} test pairs", flush=True)
    rows: dict[str, dict] = {}
    for ck in tqdm(args.checkpoint, desc="checkpoints"):
        c, net = protocol_model(ck, cfg)
        done = ck.parent / "done.json"
        best_fmr = (json.loads(done.read_text()).get("best_fmr", float("nan")) if done.is_file()
                    else float("nan"))
        rows[str(ck)] = {
            "val agreement (%)": 100 * forward_backward_agreement(Registrar(c, net), val, max_m, max_deg),
            "val FMR, teacher poses (%)": 100 * best_fmr,
            "test RR (%), GT": 100 * score(ck, test, test_rot, cfg)["RR"]}
    print(format_table(rows))
    if len(rows) >= 3:
        rr = [r["test RR (%), GT"] for r in rows.values()]
        for key in ("val agreement (%)", "val FMR, teacher poses (%)"):
            rho = spearmanr([r[key] for r in rows.values()], rr).statistic
            print(f"Spearman rank correlation with the test RR: {key.split(' (')[0]} {rho:+.2f}")


if __name__ == "__main__":
    main()
