"""Which training run to keep, without ground truth: forward-backward agreement against val FMR.

Options of a run (rival weight, schedule) cannot be chosen by the test RR without using ground
truth. For each checkpoint this prints two unsupervised criteria on the default world's
*validation* pairs, beside the test RR they should predict (ground truth, the table's 200 pairs,
``bench.common.score``, cached beside each checkpoint) and the checkpoint's step:

- the forward-backward agreement (``direg_core.evaluation.agreement``) of ``--val-pairs`` val
  pairs, registered with the ``--config`` protocol (default: the built-in defaults, as the
  table's; ``--config paper``: the paper's settings), within the RR thresholds;
- the val FMR under the teacher's poses that the trainer selected the checkpoint by
  (``done.json``'s ``best_fmr``).

and the Spearman rank correlation of each with the test RR over the checkpoints given.

    python -m bench.accuracy.selection --checkpoint runs/a/direg/best.pt runs/b/direg/best.pt ...
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from scipy.stats import spearmanr
from tqdm import tqdm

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
    sample_pairs,
    score,
    set_threads,
    test_pairs,
    write_json,
)
from direg_core.evaluation.agreement import forward_backward_agreement
from direg_core.evaluation.metrics import format_table
from direg_core.registrar import Registrar


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--checkpoint",
        type=Path,
        nargs="+",
        required=True,
        help="best.pt of trained runs (done.json beside each)",
    )
    ap.add_argument("--val-pairs", type=int, default=200, help="validation pairs for the agreement")
    add_threads_arg(ap)
    add_config_arg(ap)
    add_json_arg(ap, "selection")
    args = ap.parse_args()
    set_threads(args.threads)
    cfg = load_bench_config(args.config)
    splits, test = test_pairs(cfg, TABLE_PAIRS)
    test_rot = rotated_copy(test, seed=1)
    val = sample_pairs(splits["val"], args.val_pairs, seed=0)
    max_m, max_deg = cfg.eval.rte_threshold, cfg.eval.rre_threshold_deg
    print(
        f"{len(val)} val pairs (agreement within {max_m:g} m / {max_deg:g} deg), "
        f"{len(test)} test pairs",
        flush=True,
    )
    rows: dict[str, dict] = {}
    for ck in tqdm(args.checkpoint, desc="checkpoints"):
        c, net = protocol_model(ck, cfg)
        done = ck.parent / "done.json"
        best_fmr = (
            json.loads(done.read_text()).get("best_fmr", float("nan"))
            if done.is_file()
            else float("nan")
        )
        rows[str(ck)] = {
            "val agreement (%)": 100
            * forward_backward_agreement(Registrar(c, net), val, max_m, max_deg),
            "val FMR, teacher poses (%)": 100 * best_fmr,
            "test RR (%), GT": 100 * score(ck, test, test_rot, cfg)["RR"],
            "steps": checkpoint_step(ck),
        }
    print(format_table(rows))
    spearman: dict[str, float] = {}
    if len(rows) >= 3:
        rr = [r["test RR (%), GT"] for r in rows.values()]
        for key in ("val agreement (%)", "val FMR, teacher poses (%)"):
            rho = spearmanr([r[key] for r in rows.values()], rr).statistic
            spearman[key.split(" (")[0]] = float(rho)
            print(f"Spearman rank correlation with the test RR: {key.split(' (')[0]} {rho:+.2f}")
    write_json(
        args,
        {"checkpoints": rows, "spearman_with_test_rr": spearman},
        config=config_label(args.config),
        val_pairs=len(val),
        test_pairs=len(test),
    )


if __name__ == "__main__":
    main()
