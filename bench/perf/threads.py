"""Steps per minute of ``direg train`` with its default thread plan against hand-set thread counts.

Runs, one after another in the same invocation (so on the same machine and load), as
subprocesses from the repository root:

    python -m direg_core.cli train --budget B --out TMP/default
    python -m direg_core.cli train --budget B --out TMP/threads_K --set train.num_threads=K  # per K

for every K of ``--threads-list`` (default 1 2), each with a training budget of ``--budget``
minutes (default 2; ``--quick``: 0.5). Per run it reports, from the run's ``metrics.jsonl`` and
``last.pt``: the steps done (the last ``"kind": "train"`` record's ``step``, else the
checkpoint's), the training time (the trainer's ``elapsed_s``, which the budget counts, less the
validation time of its ``"val"`` records), steps per minute and pairs per second over that time
(batch size from the run's config), and the thread plan the trainer chose (its ``"kind":
"threads"`` record: student / labeller threads and the cores it planned for; "n/a" where the
trainer logs none). Then the ratio of the default's steps per minute to the best hand-set run's.

Data: ``direg train`` on the simulator simulates the default world's drives before training, and
there is no data cache: every run simulates again (30-80 s on 2 cores). That time is outside the
trainer's budget and outside the steps per minute here; the ``setup`` column shows it (process
wall time less the trainer's elapsed time: simulation, pair mining, model build, last checkpoint).

    python -m bench.perf.threads [--budget 2] [--threads-list 1 2] [--quick] [--out DIR]
        [--config paper] [--set KEY=VALUE ...]

``--config`` / ``--set`` go to every run (default: the built-in defaults; ``--config paper``: the
paper's settings). Without ``--out`` the runs go to a temporary folder, removed afterwards. The
figures are printed and written as JSON to ``--json`` (default runs/bench/threads.json).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.common import (
    REPO,
    add_config_arg,
    add_json_arg,
    add_set_arg,
    config_label,
    config_path,
    load_bench_config,
    markdown_table,
    write_json,
)
from direg_core.config_io import parse_overrides

DEFAULT_LABEL = "default"


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """The records of a metrics.jsonl (none if absent; a torn last line is skipped)."""
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def describe_plan(rec: dict[str, Any] | None) -> str:
    """A ``"kind": "threads"`` record as a table cell ("n/a" without one)."""
    if rec is None:
        return "n/a"
    known = [f"{k} {rec[k]}" for k in ("student", "labeller", "cores") if k in rec]
    rest = {
        k: v
        for k, v in rec.items()
        if k not in ("kind", "step", "epoch", "student", "labeller", "cores")
    }
    return ", ".join(known + [f"{k} {v}" for k, v in rest.items()]) or "n/a"


def run_figures(out: Path, batch_fallback: int) -> dict[str, Any]:
    """Steps, times, rates and the thread plan of one finished ``direg train`` run in ``out``."""
    records = read_metrics(out / "metrics.jsonl")
    train = [r for r in records if r.get("kind") == "train"]
    plan = next((r for r in records if r.get("kind") == "threads"), None)
    val_s = sum(float(r.get("val_time_s") or 0.0) for r in records if r.get("kind") == "val")
    steps, elapsed_s, batch = (train[-1]["step"] if train else None), None, batch_fallback
    last = out / "last.pt"
    if last.is_file():
        from direg_core.errors import DiregError
        from direg_core.training.checkpoint import load_checkpoint

        try:
            ck = load_checkpoint(last)
            elapsed_s = ck.trainer_state.get("elapsed_s")
            batch = ck.config.train.batch_size
            steps = ck.step if steps is None else steps
        except DiregError as e:
            print(f"  (cannot read {last}: {e})", flush=True)
    train_s = None if elapsed_s is None else max(float(elapsed_s) - val_s, 1e-9)
    return {
        "steps": steps,
        "batch_size": batch,
        "elapsed_s": elapsed_s,
        "val_s": val_s,
        "train_s": train_s,
        "steps_per_min": None if steps is None or train_s is None else 60.0 * steps / train_s,
        "steps_per_min_with_val": (
            None if steps is None or not elapsed_s else 60.0 * steps / float(elapsed_s)
        ),
        "pairs_per_s": None if steps is None or train_s is None else steps * batch / train_s,
        "thread_plan": plan,
        "thread_plan_text": describe_plan(plan),
        "metrics_records": len(records),
    }


def train_command(
    out: Path, budget: float, threads: int | None, config: str | None, sets: list[str]
) -> list[str]:
    cmd = [
        sys.executable,
        "-m",
        "direg_core.cli",
        "train",
        "--budget",
        f"{budget:g}",
        "--out",
        str(out),
    ]
    resolved = config_path(config)
    if resolved is not None:
        cmd += ["--config", str(resolved)]
    for s in sets:
        cmd += ["--set", s]
    if threads is not None:
        cmd += ["--set", f"train.num_threads={threads}"]
    return cmd


def fmt(v: Any, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--budget", type=float, default=2.0, help="training minutes per run (default 2)"
    )
    ap.add_argument("--quick", action="store_true", help="0.5 training minutes per run")
    ap.add_argument(
        "--threads-list",
        type=int,
        nargs="+",
        default=[1, 2],
        metavar="K",
        help="hand-set train.num_threads values to run beside the default (default 1 2)",
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help="keep the runs here (default: a temporary folder, removed afterwards)",
    )
    add_config_arg(ap)
    add_set_arg(
        ap, "override an option for every run, e.g. --set sim.fleet.num_drives=2 (repeatable)"
    )
    add_json_arg(ap, "threads")
    args = ap.parse_args(argv)
    budget = 0.5 if args.quick else args.budget
    overrides = parse_overrides(args.set)
    batch_fallback = load_bench_config(args.config, overrides).train.batch_size
    root = args.out or Path(tempfile.mkdtemp(prefix="bench_threads_"))
    root.mkdir(parents=True, exist_ok=True)
    runs: list[tuple[str, int | None]] = [(DEFAULT_LABEL, None)] + [
        (f"threads_{k}", k) for k in args.threads_list
    ]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    thread_env = {
        k: os.environ[k] for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS") if k in os.environ
    }
    print(
        f"direg train, {budget:g} training min per run, {config_label(args.config)}"
        f"{' ' + ' '.join(args.set) if args.set else ''}; {os.cpu_count()} CPUs"
        f"{f', {thread_env}' if thread_env else ''}; runs in {root}",
        flush=True,
    )
    rows: dict[str, dict[str, Any]] = {}
    try:
        for label, k in runs:
            out = root / label
            shutil.rmtree(out, ignore_errors=True)  # a fresh run, not a resume
            cmd = train_command(out, budget, k, args.config, args.set)
            print(f"[{label}] {' '.join(cmd[1:])}", flush=True)
            log = root / f"{label}.log"
            t0 = time.perf_counter()
            with log.open("w") as f:
                rc = subprocess.run(
                    cmd, cwd=REPO, env=env, stdout=f, stderr=subprocess.STDOUT
                ).returncode
            wall = time.perf_counter() - t0
            fig = run_figures(out, batch_fallback)
            fig.update(
                label=label,
                num_threads=k,
                returncode=rc,
                wall_s=wall,
                setup_s=None if fig["elapsed_s"] is None else wall - float(fig["elapsed_s"]),
                command=" ".join(["python"] + cmd[1:]),
            )
            if rc != 0:
                fig["log_tail"] = log.read_text(errors="replace")[-2000:]
                print(f"[{label}] exit code {rc}; log {log}:\n{fig['log_tail']}", flush=True)
            print(
                f"[{label}] {fmt(fig['steps'], 'd')} steps, "
                f"{fmt(fig['steps_per_min'], '.1f')} steps/min, "
                f"wall {wall:.0f} s; threads: {fig['thread_plan_text']}",
                flush=True,
            )
            rows[label] = fig
    finally:
        if args.out is None:
            shutil.rmtree(root, ignore_errors=True)

    table = []
    for label, r in rows.items():
        table.append(
            (
                label if r["num_threads"] is None else f"train.num_threads={r['num_threads']}",
                fmt(r["steps"], "d"),
                fmt(r["train_s"], ".0f"),
                fmt(r["val_s"], ".0f"),
                fmt(r["steps_per_min"], ".1f"),
                fmt(r["pairs_per_s"], ".2f"),
                fmt(r["setup_s"], ".0f"),
                r["thread_plan_text"],
            )
        )
    print(
        f"\n`direg train` steps over the training budget ({budget:g} min per run; validation and "
        "setup excluded), batch "
        f"{', '.join(sorted({str(r['batch_size']) for r in rows.values()}))}"
    )
    print(
        markdown_table(
            [
                "run",
                "steps",
                "train s",
                "val s",
                "steps/min",
                "pairs/s",
                "setup s",
                "thread plan (trainer's record)",
            ],
            table,
        )
    )
    hand = {lb: r for lb, r in rows.items() if r["num_threads"] is not None and r["steps_per_min"]}
    default = rows.get(DEFAULT_LABEL, {}).get("steps_per_min")
    ratio = best = None
    if hand and default:
        best = max(hand, key=lambda lb: hand[lb]["steps_per_min"])
        ratio = default / hand[best]["steps_per_min"]
        print(
            f"default / best hand-set (train.num_threads={hand[best]['num_threads']}): {ratio:.2f} "
            f"({default:.1f} / {hand[best]['steps_per_min']:.1f} steps/min)"
        )
    else:
        print("default / best hand-set: n/a (a run failed or did no step)")
    print(
        "(setup s: each run's wall time outside its training budget: simulating the world, mining "
        "pairs, building the model; `direg train` keeps no data cache, "
        "so every run simulates again)"
    )
    write_json(
        args,
        {"runs": rows, "default_over_best": ratio, "best_hand_set": best},
        budget_min=budget,
        config=config_label(args.config),
        thread_env=thread_env,
    )
    return 0 if all(r["returncode"] == 0 for r in rows.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
