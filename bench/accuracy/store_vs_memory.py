"""Training from a scan store scores what training from the same recordings in memory scores.

One invocation, one machine, one after the other:

    direg simulate --out WORK/sim                                   # the default world's drives
    direg index WORK/sim --out WORK/store
    direg train --data WORK/store --set train.max_steps=S --out WORK/store_run
    direg train --data WORK/sim   --set train.max_steps=S --out WORK/memory_run

Both runs train the same number of steps ``--steps`` (default 4000: what a 30-minute budget gives
on 2 cores at the default 137 steps/min, ``bench.perf.threads``), so the comparison does not
depend on the machine's load; each run's wall time is reported beside. Both checkpoints chosen by
the unsupervised validation (``best.pt``) are scored on the default world's ``--pairs`` test pairs
and their rotated copies with the bench protocol (``bench.common.score``).

    python -m bench.accuracy.store_vs_memory [--steps 4000] [--pairs 200] [--work DIR]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bench.common import (
    RUNS,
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--work", type=Path, default=RUNS / "store_vs_memory")
    add_json_arg(ap, "store_vs_memory")
    args = ap.parse_args()
    from direg_core.config import DiregConfig

    w = args.work
    w.mkdir(parents=True, exist_ok=True)
    if not (w / "sim" / "sim_meta.json").is_file():
        run_direg("simulate", "--out", str(w / "sim"))
    run_direg("index", str(w / "sim"), "--out", str(w / "store"))
    steps = ["--set", f"train.max_steps={args.steps}"]
    wall = {}
    for name, data in (("store", w / "store"), ("memory", w / "sim")):
        run = w / f"{name}_run"
        if not (run / "best.pt").is_file() or not finished_run(run, args.steps):
            wall[name] = run_direg("train", "--data", str(data), "--out", str(run), *steps)
    cfg = DiregConfig()
    _, test = test_pairs(cfg, args.pairs)
    test_rot = rotated_copy(test, seed=1)
    rows, figures = [], {}
    for name in ("store", "memory"):
        best = w / f"{name}_run" / "best.pt"
        s = score(best, test, test_rot, cfg)
        figures[name] = {**s, "best_step": checkpoint_step(best), "wall_s": wall.get(name)}
        rows.append(
            [
                name,
                args.steps,
                checkpoint_step(best),
                f"{100 * s['RR']:.1f}",
                f"{100 * s['RR rotated']:.1f}",
                f"{wall[name] / 60:.1f}" if name in wall else "cached",
            ]
        )
    print(
        markdown_table(
            ["data", "steps", "best.pt step", "RR %", "RR rotated %", "train wall min"], rows
        )
    )
    write_json(args, figures, steps=args.steps, pairs=len(test))


if __name__ == "__main__":
    main()
