"""Training throughput by world size: 1 rank against 2 torch.distributed ranks, same machine.

On the default world's scan store (``direg simulate`` + ``direg index`` into ``--work``, reused
when there), one after another:

    direg train --data STORE --set train.max_steps=S --out WORK/r1              # 1 rank
    direg train --data STORE --set train.max_steps=S --nproc 2 --out WORK/r2 \\
        --set train.overlap_teacher=false                                       # 2 ranks
    direg train --data STORE --set train.max_steps=S --nproc 2 --out WORK/r2o   # + labellers

Per run, from its ``metrics.jsonl`` and ``last.pt``: steps/s over the training time (the
trainer's ``elapsed_s`` less validation), pairs/s (steps/s x batch x ranks), and the step's mean
breakdown in ms (``t_*`` of the train records: data, teacher network, teacher RANSAC, student
forward + loss, backward + EMA, the wait for the overlapped labeller). DDP's gradient all-reduce
runs inside the backward (overlapped with it by DDP's buckets), so it shows as the growth of
``backward_ema`` from 1 to 2 ranks; the ranks' BatchNorm average is ``sync``.

    python -m bench.perf.distributed [--steps 40] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from bench.common import RUNS, add_json_arg, markdown_table, run_direg, write_json

RUNS_TABLE = [
    ("1 rank", 1, []),
    ("2 ranks", 2, ["--set", "train.overlap_teacher=false"]),
    ("2 ranks + labellers", 2, []),
]
STAGES = (
    "data",
    "teacher_net",
    "teacher_ransac",
    "student_fwd_loss",
    "backward_ema",
    "sync",
    "label_wait",
)


def summarise(run: Path, world: int) -> dict[str, Any]:
    from direg_core.config import DiregConfig
    from direg_core.training.checkpoint import load_checkpoint

    recs = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines() if ln]
    train = [r for r in recs if r.get("kind") == "train"]
    ck = load_checkpoint(run / "last.pt")
    val_s = sum(r.get("runtime_s", 0.0) for r in recs if r.get("kind") == "val")
    steps_s = ck.step / max(float(ck.trainer_state["elapsed_s"]) - val_s, 1e-9)
    n = sum(r.get("steps_in_window", 1) for r in train)
    ms = {
        s: 1000 * sum(r.get(f"t_{s}", 0.0) * r.get("steps_in_window", 1) for r in train) / n
        for s in STAGES
    }
    return {
        "steps": ck.step,
        "steps_per_s": steps_s,
        "pairs_per_s": steps_s * DiregConfig().train.batch_size * world,
        "ms": ms,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--work", type=Path, default=RUNS / "bench_distributed")
    add_json_arg(ap, "distributed")
    args = ap.parse_args()
    w = args.work
    w.mkdir(parents=True, exist_ok=True)
    if not (w / "sim" / "sim_meta.json").is_file():
        run_direg("simulate", "--out", str(w / "sim"))
    if not (w / "store" / "store.json").is_file():
        run_direg("index", str(w / "sim"), "--out", str(w / "store"))
    figures, rows = {}, []
    for name, world, extra in RUNS_TABLE:
        run = w / name.replace(" ", "_").replace("+", "")
        argv = ["train", "--data", str(w / "store"), "--out", str(run)]
        argv += ["--set", f"train.max_steps={args.steps}", "--set", "train.val_pairs=20", *extra]
        if world > 1:
            argv += ["--nproc", str(world)]
        wall = run_direg(*argv)
        figures[name] = {**summarise(run, world), "wall_s": wall, "world_size": world}
        f = figures[name]
        rows.append(
            [name, f["steps"], f"{f['steps_per_s']:.2f}", f"{f['pairs_per_s']:.1f}"]
            + [f"{f['ms'][s]:.0f}" for s in STAGES]
        )
    print(markdown_table(["run", "steps", "steps/s", "pairs/s", *STAGES], rows))
    write_json(args, figures, steps=args.steps)


if __name__ == "__main__":
    main()
