"""``direg train``'s throughput late in a run: a finished run resumed for more steps, with the
defaults (the default world, the overlapped labeller process, the threads ``direg train`` picks).

Early steps label more candidates than late ones (the usable share of the teacher's labels rises
from ~0.3 to ~0.7), so a run from scratch says little about the hours a run spends trained.
This copies ``--checkpoint`` (a ``last.pt``) into ``--out``, raises its planned step count by
``--steps`` and resumes it, timing every step (wall, after the first two: the labeller process
starts during those). Prints pairs/s and the step's mean breakdown in ms.

    python -m bench.perf.resumed_training --checkpoint runs/steps5324/direg/last.pt [--steps 330]

The trainer is driven in process, so
``PYTHONPATH=OTHER_CHECKOUT python bench/perf/resumed_training.py ...`` times another commit's
code on the same checkpoint. Figures: printed, and as JSON in ``--json`` (default
runs/bench/resumed_training.json).
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from bench.common import RUNS, add_json_arg, write_json
from direg_core.config import DiregConfig
from direg_core.sources import training_pairs
from direg_core.training.logging import StepStats
from direg_core.training.trainer import Trainer

STAGES = ("data", "teacher", "label_wait", "student_fwd_loss", "backward_ema")


def resumed(checkpoint: Path, steps: int, out: Path) -> dict:
    """Resume a copy of ``checkpoint`` for ``steps`` more steps; per-step walls and means."""
    out.mkdir(parents=True, exist_ok=True)
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    start = int(ck["step"])
    ck["trainer_state"]["total_steps"] = start + steps
    torch.save(ck, out / "last.pt")
    cfg = DiregConfig()
    splits = training_pairs(cfg)
    tr = Trainer(cfg, splits["train"], splits["val"], out, resume_from=out / "last.pt")
    walls: list[float] = []
    real_step = tr._train_step

    def timed_step(prefetch: bool = False) -> StepStats:
        t0 = time.perf_counter()
        stats = real_step(prefetch=prefetch)
        walls.append(time.perf_counter() - t0)
        return stats

    setattr(tr, "_train_step", timed_step)  # noqa: B010 (a method replaced for timing)
    res = tr.fit(progress=False)
    tr.close()
    steady = float(np.mean(walls[2:]))
    usable = [r["usable_labels"] for r in tr.log.read() if r.get("kind") == "train"]
    return {
        "from_step": start,
        "steps": len(walls),
        "pairs_per_s": cfg.train.batch_size / steady,
        "wall_step_ms": 1000 * steady,
        "train_wall_s": float(sum(walls)),
        "usable_labels": float(np.mean(usable)) if usable else float("nan"),
        "ms": {k: 1000 * res.timings.get(k, 0.0) for k in STAGES},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, required=True, help="a finished run's last.pt")
    ap.add_argument("--steps", type=int, default=330)
    ap.add_argument("--out", type=Path, default=RUNS / "resumed_training")
    add_json_arg(ap, "resumed_training")
    args = ap.parse_args()
    if args.out.exists():
        shutil.rmtree(args.out)
    r = resumed(args.checkpoint, args.steps, args.out)
    ms = ", ".join(f"{k} {v:.0f}" for k, v in r["ms"].items())
    print(
        f"from step {r['from_step']}, {r['steps']} steps: {r['pairs_per_s']:.1f} pairs/s, "
        f"{r['wall_step_ms']:.0f} ms per step (usable share of labels {r['usable_labels']:.2f}); "
        f"mean ms per step: {ms}"
    )
    write_json(args, r)


if __name__ == "__main__":
    main()
