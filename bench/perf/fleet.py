"""Fleet scale: index, store, mine and train from simulated fleets of growing size.

For every fleet size in ``--drives`` (default 6 24 96 drives of the default world; the same roads
driven more often, as a real fleet's are):

1. ``direg simulate --set sim.fleet.num_drives=N`` (in process, ``--sim-workers`` workers);
2. ``direg index SIM --out STORE --workers W`` for each W of ``--workers`` (default 1 2), each
   into a fresh store, as a subprocess: wall time, scans/s, peak RSS of the main process and of
   the largest worker;
3. the store: bytes per scan on disk, mining time (``store.pairs.mine_store``, in process);
4. ``direg train --data STORE --set train.max_steps=S`` (default 30) as a subprocess: peak RSS
   of the training process and of its labeller process, steps/s;
5. the loader: ``StorePairs`` reading ``--loader-pairs`` random training pairs in one process
   (scans/s), against what a training step consumes (steps/s x batch x label_pool x 2 scans);
6. the in-memory path it replaces (``BagReader`` + ``mine_pairs``, a subprocess): read and mine
   time, peak RSS.

Then mining on 10^6 scans, measured: the largest fleet's scan table repeated under new drive
names until it holds ``--mine-scans`` scans (the same places driven many more times, which the
``candidates_per_scan`` cap keeps at O(n log n)). And an extrapolation to 10^6 scans of index
time, disk and memory from a linear fit over the fleet sizes, labelled as such.

    python -m bench.perf.fleet [--drives 6 24 96] [--workers 1 2] [--train-steps 30]
        [--work DIR] [--keep] [--quick]

``--quick``: fleets of 4 and 6 drives, 5 training steps. Figures are printed and written as JSON
to ``--json`` (default runs/bench/fleet.json).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import REPO, add_json_arg, markdown_table, write_json

RSS_WRAPPER = """
import json, sys
from direg_core.cli import main
print("RSS_JSON " + json.dumps({"rc": main(sys.argv[1:])}))
"""

MEMORY_PATH = """
import json, sys, time
from direg_core.config import DiregConfig
from direg_core.io.bags import BagReader
from direg_core.io.pairs import mine_pairs
cfg = DiregConfig()
t0 = time.perf_counter(); scans = list(BagReader.from_config(cfg.data, sys.argv[1:]))
t1 = time.perf_counter(); pairs = mine_pairs(scans, cfg.data.mining); t2 = time.perf_counter()
print("RSS_JSON " + json.dumps({"read_s": t1 - t0, "mine_s": t2 - t1, "scans": len(scans)}))
"""


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*/children"):
            try:
                kids = [int(k) for k in task.read_text().split()]
            except OSError:
                continue
            out += kids
            todo += kids
    return out


def run_measured(code: str, args: list[str]) -> tuple[dict[str, Any], float]:
    """Run ``code`` in a fresh interpreter; its result, wall time and peak RSS (MB) of the
    process and of its largest descendant, sampled from /proc every 50 ms (ru_maxrss would
    count the memory of the bench process it was forked from)."""
    t0 = time.perf_counter()
    # Output into files, not pipes: a progress bar fills a 64 KB pipe that nobody reads while
    # we poll, and the process then blocks on its next write.
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(
            [sys.executable, "-c", code, *args], cwd=REPO, stdout=out, stderr=err, text=True
        )
        peak_main = peak_child = 0.0
        while proc.poll() is None:
            peak_main = max(peak_main, _rss_mb(proc.pid))
            for kid in _descendants(proc.pid):
                peak_child = max(peak_child, _rss_mb(kid))
            time.sleep(0.05)
        wall = time.perf_counter() - t0
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
    line = [ln for ln in stdout.splitlines() if ln.startswith("RSS_JSON ")]
    if proc.returncode != 0 or not line or json.loads(line[-1][9:]).get("rc", 0) != 0:
        raise SystemExit(f"failed: {args}\n{stdout[-2000:]}\n{stderr[-3000:]}")
    return {**json.loads(line[-1][9:]), "self_mb": peak_main, "children_mb": peak_child}, wall


def simulate_fleet(n: int, out: Path, workers: int) -> tuple[int, float]:
    from direg_core.config_io import load_config, parse_overrides
    from direg_core.sim.record import simulate

    cfg = load_config(None, parse_overrides([f"sim.fleet.num_drives={n}"]))
    meta = out / "sim_meta.json"
    if meta.is_file():  # simulated by an earlier run into the same --work
        m = json.loads(meta.read_text())
        t = m["timings_s"]
        return sum(d["scans"] for d in m["drives"]), float(t["world"] + t["drives"] + t["plot"])
    t0 = time.perf_counter()
    summary = simulate(cfg, out, workers=workers)
    return sum(d["scans"] for d in summary.drives), time.perf_counter() - t0


def loader_rate(store: Path, n: int) -> float:
    """Random training pairs read per second from the store, one process (scans/s = 2 x)."""
    from direg_core.store.pairs import StorePairs

    pairs = StorePairs(store, "train", cache=0)
    idx = np.random.default_rng(0).integers(0, len(pairs), n)
    t0 = time.perf_counter()
    for i in idx.tolist():
        pairs[i]
    return n / (time.perf_counter() - t0)


def train_rate(run: Path) -> float:
    """Steps per second of a training run (its ``train`` records' timings, validation left out)."""
    recs = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines() if ln]
    train = [r for r in recs if r.get("kind") == "train"]
    if not train:
        return float("nan")
    steps = train[-1]["step"]
    vals = sum(r.get("runtime_s", 0.0) for r in recs if r.get("kind") == "val")
    from direg_core.training.checkpoint import load_checkpoint

    elapsed = float(load_checkpoint(run / "last.pt").trainer_state["elapsed_s"])
    return steps / max(elapsed - vals, 1e-9)


def fit_line(x: list[float], y: list[float], at: float) -> float:
    """y = a + b x through the points (least squares), evaluated at ``at``: indexing, disk and
    the memory that grows at all grow linearly in scans; a constant stays constant."""
    b, a = np.polyfit(x, y, 1)
    return float(a + b * at)


def bench_fleet(n: int, work: Path, args: argparse.Namespace) -> dict[str, Any]:
    from direg_core.config import DiregConfig
    from direg_core.store.pairs import mine_store
    from direg_core.store.scan_store import ScanStore

    sim = work / f"sim_{n}"
    scans, sim_s = simulate_fleet(n, sim, args.sim_workers)
    row: dict[str, Any] = {"drives": n, "scans": scans, "simulate_s": sim_s}
    store = None
    for w in args.workers:
        store = work / f"store_{n}_w{w}"
        shutil.rmtree(store, ignore_errors=True)
        rss, wall = run_measured(
            RSS_WRAPPER, ["index", str(sim), "--out", str(store), "--workers", str(w)]
        )
        row[f"index_w{w}"] = {
            "wall_s": wall,
            "scans_per_s": scans / wall,
            "rss_main_mb": rss["self_mb"],
            "rss_worker_mb": rss["children_mb"],
        }
    assert store is not None
    st = ScanStore(store)
    row["bytes_per_scan"] = st.disk_bytes() / len(st)
    t0 = time.perf_counter()
    pairs = mine_store(st, DiregConfig().data.mining)
    row["mine_s"], row["pairs"] = time.perf_counter() - t0, pairs
    run = work / f"train_{n}"
    shutil.rmtree(run, ignore_errors=True)
    rss, wall = run_measured(
        RSS_WRAPPER,
        ["train", "--data", str(store), "--out", str(run)]
        + ["--set", f"train.max_steps={args.train_steps}", "--set", "train.val_pairs=50"],
    )
    cfg = DiregConfig()
    steps_s = train_rate(run)
    row["train"] = {
        "wall_s": wall,
        "steps_per_s": steps_s,
        "rss_main_mb": rss["self_mb"],
        "rss_labeller_mb": rss["children_mb"],
        "scans_per_s_consumed": steps_s * cfg.train.batch_size * cfg.train.label_pool * 2,
    }
    row["loader_scans_per_s"] = 2 * loader_rate(store, args.loader_pairs)
    mem, _ = run_measured(MEMORY_PATH, [str(sim)])
    row["in_memory"] = {"read_s": mem["read_s"], "mine_s": mem["mine_s"], "rss_mb": mem["self_mb"]}
    return row


def mine_million(store: Path, target: int) -> dict[str, Any]:
    """Mining measured on ``target`` scans: the store's table repeated under new drive names."""
    from direg_core.config import DiregConfig
    from direg_core.io.mining import ScanTable, mine_ids
    from direg_core.store.scan_store import ScanStore

    base = ScanStore(store).table()
    copies = []
    for k in range(max(1, -(-target // len(base)))):
        t = ScanTable(
            [f"{name}~{k}" for name in base.drive_names],
            base.drive, base.index, base.stamp, base.xy, base.yaw, base.place,
        )  # fmt: skip
        copies.append(t)
    table = ScanTable.concat(copies)
    t0 = time.perf_counter()
    ids = mine_ids(table, DiregConfig().data.mining)
    return {
        "scans": len(table),
        "mine_s": time.perf_counter() - t0,
        "pairs": {k: len(v) for k, v in ids.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--drives", type=int, nargs="+", default=[6, 24, 96])
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--sim-workers", type=int, default=0, help="simulate workers (0: per core)")
    ap.add_argument("--train-steps", type=int, default=30)
    ap.add_argument("--loader-pairs", type=int, default=2000)
    ap.add_argument("--mine-scans", type=int, default=1_000_000)
    ap.add_argument("--work", type=Path, help="keep the fleets and stores here (default: a tmp)")
    ap.add_argument("--quick", action="store_true")
    add_json_arg(ap, "fleet")
    args = ap.parse_args()
    if args.quick:
        args.drives, args.train_steps, args.loader_pairs, args.mine_scans = [4, 6], 5, 200, 50_000
    work = args.work or Path(tempfile.mkdtemp(prefix="direg-fleet-"))
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    try:
        for n in args.drives:
            print(f"fleet of {n} drives ...", flush=True)
            rows.append(bench_fleet(n, work, args))
            print(json.dumps(rows[-1], indent=1), flush=True)
        largest = work / f"store_{args.drives[-1]}_w{args.workers[-1]}"
        million = mine_million(largest, args.mine_scans)
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    w = args.workers
    header = [
        "drives",
        "scans",
        *(f"index {k}w s (scans/s)" for k in w),
        "index RSS main/worker MB",
    ]
    header += ["B/scan", "mine s", "train RSS main/labeller MB", "loader / needed scans/s"]
    header += ["in-memory read+mine s, RSS MB"]
    table = []
    for r in rows:
        iw = r[f"index_w{w[-1]}"]
        table.append(
            [r["drives"], r["scans"]]
            + [
                f"{r[f'index_w{k}']['wall_s']:.1f} ({r[f'index_w{k}']['scans_per_s']:.0f})"
                for k in w
            ]
            + [f"{iw['rss_main_mb']:.0f} / {iw['rss_worker_mb']:.0f}", f"{r['bytes_per_scan']:.0f}"]
            + [f"{r['mine_s']:.2f}"]
            + [f"{r['train']['rss_main_mb']:.0f} / {r['train']['rss_labeller_mb']:.0f}"]
            + [f"{r['loader_scans_per_s']:.0f} / {r['train']['scans_per_s_consumed']:.0f}"]
            + [
                f"{r['in_memory']['read_s'] + r['in_memory']['mine_s']:.1f}, "
                f"{r['in_memory']['rss_mb']:.0f}"
            ]
        )
    print(markdown_table(header, table))
    first, last = rows[0], rows[-1]
    growth = last["train"]["rss_main_mb"] / first["train"]["rss_main_mb"] - 1
    print(
        f"training RSS from {first['drives']} to {last['drives']} drives: "
        f"{first['train']['rss_main_mb']:.0f} -> {last['train']['rss_main_mb']:.0f} MB "
        f"({100 * growth:+.1f} %)"
    )
    print(
        f"mining measured on {million['scans']} scans: {million['mine_s']:.1f} s, pairs "
        + " / ".join(f"{k} {v}" for k, v in million["pairs"].items())
    )
    x = [float(r["scans"]) for r in rows]
    extrap = {}
    if len(rows) >= 2:
        at = 1e6
        extrap = {
            **{
                f"index_w{k}_s": fit_line(x, [r[f"index_w{k}"]["wall_s"] for r in rows], at)
                for k in w
            },
            "disk_gb": at * float(np.mean([r["bytes_per_scan"] for r in rows])) / 1e9,
            "index_rss_main_mb": fit_line(
                x, [r[f"index_w{w[-1]}"]["rss_main_mb"] for r in rows], at
            ),
            "train_rss_main_mb": fit_line(x, [r["train"]["rss_main_mb"] for r in rows], at),
            "in_memory_rss_mb": fit_line(x, [r["in_memory"]["rss_mb"] for r in rows], at),
        }
        print(
            "EXTRAPOLATION to 10^6 scans (linear fit over the fleets above, not measured): "
            + ", ".join(f"{k} {v:.1f}" for k, v in extrap.items())
        )
    write_json(args, {"fleets": rows, "mine_measured": million, "extrapolation_1e6": extrap})


if __name__ == "__main__":
    main()
