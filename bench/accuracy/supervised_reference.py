"""direg against a supervised reference with every advantage direg has, on the same budget.

Three runs on the default world, the same number of steps each (``--steps``, default 4,000):

- ``direg``: the default, unsupervised;
- ``supervised_strong``: ``--mode supervised`` with the defaults, so ``train.rival_negatives`` is
  on: ground-truth positives plus the negatives of the poses the model's own RANSAC finds that
  ground truth calls wrong (``pseudo_labels.ground_truth_rivals``), the same matching, prior
  score and RANSAC budget as direg's teacher;
- ``supervised_plain``: the previous reference, positives only (``train.rival_negatives=false``).

The supervised runs take one thread each (``train.num_threads=1``; they have no labelling
process to give the second core to), so they can run side by side. Each ``best.pt`` (chosen by the
unsupervised validation, no ground truth) is scored with the bench protocol
(``bench.common.score``) on the 200 table pairs, their rotated copies and the 500 held-out pairs.
A run whose ``last.pt`` already holds ``--steps`` steps is not trained again.

    python -m bench.accuracy.supervised_reference [--steps 4000] [--work runs/gen]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bench.common import (
    RUNS,
    TABLE_PAIRS,
    add_json_arg,
    checkpoint_step,
    finished_run,
    markdown_table,
    rotated_copy,
    run_direg,
    score,
    test_pairs,
    write_json,
)

RUNS_OF = {
    "direg": [],
    "supervised_strong": ["--mode", "supervised", "--set", "train.num_threads=1"],
    "supervised_plain": [
        "--mode", "supervised", "--set", "train.num_threads=1",
        "--set", "train.rival_negatives=false",
    ],
}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--held-out", type=int, default=500)
    ap.add_argument("--work", type=Path, default=RUNS / "gen")
    add_json_arg(ap, "supervised_reference")
    args = ap.parse_args()
    from direg_core.config import DiregConfig

    wall: dict[str, float] = {}
    for name, extra in RUNS_OF.items():
        run = args.work / name
        if not finished_run(run, args.steps, extra):
            steps = ["--set", f"train.max_steps={args.steps}"]
            wall[name] = run_direg("train", "--out", str(run), *steps, *extra)
    cfg = DiregConfig()
    _, table = test_pairs(cfg, TABLE_PAIRS)
    _, held = test_pairs(cfg, args.held_out, held_out=True)
    rot = rotated_copy(table, seed=1)
    rows, figures = [], {}
    for name in RUNS_OF:
        best = args.work / name / "best.pt"
        s = score(best, table, rot, cfg)
        h = score(best, held, rotated_copy(held, seed=1), cfg)
        figures[name] = {"table": s, "held_out": h, "best_step": checkpoint_step(best)}
        rows.append(
            [
                name,
                args.steps,
                checkpoint_step(best),
                f"{100 * s['RR']:.1f}",
                f"{100 * s['RR rotated']:.1f}",
                f"{100 * h['RR']:.1f}",
                f"{s['RTE_median']:.3f} / {s['RRE_median']:.3f}",
                f"{wall[name] / 60:.1f}" if name in wall else "earlier",
            ]
        )
    header = ["run", "steps", "best.pt step", "RR %", "RR rotated %", "RR held-out %"]
    header += ["median RTE / RRE (m / deg)", "train wall min"]
    print(markdown_table(header, rows))
    write_json(args, figures, steps=args.steps)


if __name__ == "__main__":
    main()
