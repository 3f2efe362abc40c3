"""What the default network's narrower widths cost in accuracy and give in speed, same budget.

The default widths (``model.encoder_channels`` 32-64-64-128, ``decoder_channels`` 64-64-64-64)
against FCGF's, the ``wide`` preset (``config/wide.yaml``: 128 and 256 channels at strides 4 and
8, which ``bench.perf.network_width`` shows hold most of the arithmetic). Each variant is trained
as direg's default run with only its preset added (``--steps``, default 4,000; the default's run
is shared with ``bench.accuracy.supervised_reference`` in ``--baseline``; a run whose checkpoint
holds other widths is trained again: ``bench.common.finished_run``), and its ``best.pt`` (chosen
without ground truth) is scored with the bench protocol on the 200 table pairs, their rotated
copies and the 500 held-out pairs.
Beside it: the median pair forward on one thread (``network_width``'s measure), and the training
step of ``direg train`` with its defaults (the teacher in its labeller process on the second
core) over ``--speed-steps`` steps: the stage times of the last logging window and the student's
loop (data + waiting for labels + forward and loss + backward and EMA), which sets the pace.

    python -m bench.accuracy.widths [--steps 4000] [--work runs/width]
        [--baseline runs/gen/direg] [--speed-steps 400]

Figures: printed, and as JSON in ``--json`` (default runs/bench/widths.json).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Any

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
    set_threads,
    test_pairs,
    write_json,
)
from bench.perf.network_width import gemm_rate, measure

# name: the ``direg train`` arguments of the variant (a preset of config/, or none).
VARIANTS = {"default": [], "wide": ["--config", "wide"]}


def _model(extra: list[str]) -> Any:
    """The model config of a variant, read from its preset."""
    from direg_core.config import DiregConfig
    from direg_core.config_io import load_config

    return load_config(extra[1]).model if extra else DiregConfig().model


def _widths(extra: list[str]) -> tuple[list[int], list[int]]:
    """The (encoder, decoder) widths of a variant."""
    m = _model(extra)
    return m.encoder_channels, m.decoder_channels


STAGES = ("t_data", "t_label_wait", "t_student_fwd_loss", "t_backward_ema")


def train_speed(run: Path, steps: int, extra: list[str]) -> dict[str, Any]:
    """A fresh ``direg train`` of ``steps`` steps: its last window's stage times (ms) and the
    student loop's step and pairs/s."""
    from direg_core.config import DiregConfig

    shutil.rmtree(run, ignore_errors=True)
    wall = run_direg("train", "--out", str(run), "--set", f"train.max_steps={steps}", *extra)
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    last = [r for r in rows if r["kind"] == "train"][-1]
    ms = {k: 1e3 * v for k, v in last.items() if k.startswith("t_")}
    step = sum(ms[k] for k in STAGES)
    return {
        "wall_s": wall,
        "ms": ms,
        "step_ms": step,
        "pairs_s": DiregConfig().train.batch_size / step * 1e3,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--held-out", type=int, default=500)
    ap.add_argument("--work", type=Path, default=RUNS / "width")
    ap.add_argument("--baseline", type=Path, default=RUNS / "gen" / "direg")
    ap.add_argument("--speed-steps", type=int, default=400)
    add_json_arg(ap, "widths")
    args = ap.parse_args()
    from direg_core.config import DiregConfig

    runs = {name: args.work / name for name in VARIANTS}
    runs["default"] = args.baseline
    for name, run in runs.items():
        if not finished_run(run, args.steps, VARIANTS[name]):
            steps = ["--set", f"train.max_steps={args.steps}"]
            run_direg("train", "--out", str(run), *steps, *VARIANTS[name])
    cfg = DiregConfig()
    _, table = test_pairs(cfg, TABLE_PAIRS)
    _, held = test_pairs(cfg, args.held_out, held_out=True)
    rot = rotated_copy(table, seed=1)
    set_threads(1)  # the forward's timing: one thread, as bench.perf.network_width
    rate = gemm_rate()
    rows, figures = [], {}
    for name, run in runs.items():
        best = run / "best.pt"
        s = score(best, table, rot, cfg)
        h = score(best, held, rotated_copy(held, seed=1), cfg)
        speed = measure(table[:40], *_widths(VARIANTS[name]), rate)
        figures[name] = {
            "table": s,
            "held_out": h,
            "best_step": checkpoint_step(best),
            "speed": speed,
        }
        rows.append(
            [
                name,
                f"{speed['encoder']} / {speed['decoder']}",
                f"{speed['params']:,}",
                checkpoint_step(best),
                f"{100 * s['RR']:.1f}",
                f"{100 * s['RR rotated']:.1f}",
                f"{100 * h['RR']:.1f}",
                f"{s['RTE_median']:.3f} / {s['RRE_median']:.3f}",
                f"{speed['pair_forward_ms']:.1f}",
                f"{speed['mflop_per_pair']:.0f}",
            ]
        )
    header = ["network", "encoder / decoder", "params", "best.pt step", "RR %", "RR rotated %"]
    header += ["RR held-out %", "median RTE / RRE (m / deg)", "pair forward (ms, 1 thread)"]
    header += ["MFLOP / pair"]
    print(f"\n{args.steps} training steps each\n")
    print(markdown_table(header, rows))
    speed_rows = []
    for name, extra in VARIANTS.items():
        sp = train_speed(args.work / f"speed_{name}", args.speed_steps, extra)
        figures[name]["train_speed"] = sp
        ms = sp["ms"]
        speed_rows.append(
            [name]
            + [f"{ms[k]:.0f}" for k in ("t_teacher_net", "t_teacher_ransac", *STAGES)]
            + [f"{sp['step_ms']:.0f}", f"{sp['pairs_s']:.1f}", f"{sp['wall_s']:.0f}"]
        )
    print(f"\n`direg train` with its defaults, {args.speed_steps} steps, last window (ms)\n")
    head = ["network", "teacher net", "teacher RANSAC", "data", "label wait", "student fwd + loss"]
    head += ["backward + EMA", "step", "pairs/s", "wall (s)"]
    print(markdown_table(head, speed_rows))
    write_json(args, figures, steps=args.steps)


if __name__ == "__main__":
    main()
