"""On-disk scan store formats: append cost, size, random-read latency, scans/s and RSS growth.

    python -m bench.perf.store_formats [--quick] [--drives 24] [--scans 650] [--candidates ...]

Makes a synthetic, seeded fleet (``--drives`` drives of ``--scans`` radar scans, each of 80-420
points: x y z float32, rcs v_r float32, a stamp, a coarse and a GT pose) and writes it once per
candidate store to a temporary folder, timing each drive's write (the cost of appending a drive):

* ``npy_pread``: per drive ``points.npy`` (N, 3) f32, ``features.npy`` (N, 2) f32, ``offsets.npy``
  (n+1,) i64, ``stamps.npy``, ``coarse.npy`` and ``gt.npy`` (n, 4, 4) f64; a scan is read with
  ``os.preadv`` at the offset the .npy header gives (the project's store; the reader is inline);
* ``npy_mmap``: the same files through ``np.load(mmap_mode="r")``, a scan copied out of the map;
* ``parquet``: one file per drive, one row per scan (``list<float>`` points and features, the
  stamp and poses), ``--parquet-group`` scans per row group, snappy, no dictionary; a scan is
  its row group's row (the group read and decoded);
* ``arrow_ipc`` / ``arrow_ipc_mmap``: an Arrow IPC (Feather v2) file per drive, one record batch
  per scan (``fixed_size_list<float32>[3]`` points, ``[2]`` features), read with
  ``get_batch`` through a plain file (``pa.OSFile``) or a memory map (``pa.memory_map``);
* ``zarr``: per drive a zarr group (v3 where installed) of one flat points array and one flat
  features array chunked by ``--zarr-chunk`` points (zarr's default codec), the offsets, stamps
  and poses beside them.

Each store is then fsynced and its pages dropped from the page cache (``posix_fadvise``
``DONTNEED``, its own files only), and a fresh process opens it and reads the same seeded random
scans across all drives: the first ``--cold-reads`` timed one by one from a cold cache (median,
p95, bytes the kernel read from disk); then it reads the store's files once with plain reads (the
whole store in the page cache, nothing mapped) and times the rest (up to ``--reads`` in all)
warm (median, p95, scans/s: the format's own cost); the process's RSS (anonymous and
file-backed, /proc/self/status) is taken after opening and after all the reads. The parent then
checks 200 random scans of each store against the fleet. A candidate whose package is missing
says "not installed" and is skipped. Write times are to the page cache (no fsync). Figures:
printed, and as JSON in ``--json`` (default runs/bench/store_formats.json).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import REPO, add_json_arg, markdown_table, median_p95, write_json
from bench.perf.store_candidates import (
    CANDIDATES,
    PACKAGE,
    Drive,
    make_drive,
    open_reader,
    writer_for,
)


def files_under(root: Path) -> Iterator[Path]:
    for dirpath, _, names in os.walk(root):
        for n in names:
            yield Path(dirpath) / n


def disk_usage(root: Path) -> tuple[int, int, int]:
    """(apparent bytes, allocated bytes, files) under ``root``."""
    size = alloc = count = 0
    for p in files_under(root):
        st = p.stat()
        size, alloc, count = size + st.st_size, alloc + st.st_blocks * 512, count + 1
    return size, alloc, count


def drop_cache(root: Path) -> None:
    """Write back and evict this store's own pages from the page cache (nobody else's)."""
    for p in files_under(root):
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
            if hasattr(os, "posix_fadvise"):
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def warm_page_cache(root: Path) -> None:
    """Read every file of the store once with plain reads: all its pages in the page cache, none
    mapped into this process (so none in its RSS)."""
    buf = bytearray(1 << 20)
    for p in files_under(root):
        with open(p, "rb", buffering=0) as f:
            while f.readinto(buf):
                pass


def memory_kb() -> dict[str, int]:
    """VmRSS, RssAnon and RssFile (kB) from /proc/self/status; psutil's RSS where that is absent."""
    out: dict[str, int] = {}
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            key, _, val = line.partition(":")
            if key in ("VmRSS", "RssAnon", "RssFile"):
                out[key] = int(val.split()[0])
    except OSError:
        pass
    if "VmRSS" not in out:
        try:
            import psutil

            out["VmRSS"] = psutil.Process().memory_info().rss // 1024
        except ImportError:
            pass
    return out


def disk_read_bytes() -> int | None:
    """Bytes this process has had the kernel fetch from storage (/proc/self/io)."""
    try:
        for line in Path("/proc/self/io").read_text().splitlines():
            if line.startswith("read_bytes:"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def random_picks(counts: list[int], n: int, seed: int) -> list[tuple[int, int]]:
    """``n`` seeded (drive, scan) picks, uniform over all scans of the fleet."""
    starts = np.r_[0, np.cumsum(counts)]
    g = np.random.default_rng(seed + 1).integers(0, starts[-1], n)
    d = np.searchsorted(starts, g, side="right") - 1
    return [(int(a), int(b)) for a, b in zip(d, g - starts[d])]


def worker(name: str, root: Path, reads: int, cold: int, seed: int) -> dict[str, Any]:
    """In a fresh process: open the store, read the random scans, time them, watch the RSS."""
    gc.collect()
    mem0 = memory_kb()
    t = time.perf_counter()
    reader = open_reader(name, root)
    open_s = time.perf_counter() - t
    picks = random_picks(reader.counts, reads, seed)
    gc.collect()
    mem_open = memory_kb()
    lat = np.empty(len(picks))
    io0 = disk_read_bytes()
    io_cold = None
    mem_cold: dict[str, int] = {}
    t_cold = t_warm = 0.0
    for k, (d, i) in enumerate(picks):
        if k == cold:
            mem_cold = memory_kb()
            io1 = disk_read_bytes()
            io_cold = None if io0 is None or io1 is None else io1 - io0
            warm_page_cache(root)
        t = time.perf_counter()
        scan = reader.read(d, i)
        dt = time.perf_counter() - t
        lat[k] = dt
        if k < cold:
            t_cold += dt
        else:
            t_warm += dt
        del scan
    if io_cold is None and io0 is not None:
        io1 = disk_read_bytes()
        io_cold = None if io1 is None else io1 - io0
    gc.collect()
    mem_end = memory_kb()
    arrow_pool = None
    if "pyarrow" in sys.modules:  # what Arrow's allocator holds against what it keeps from the OS
        pa = sys.modules["pyarrow"]
        pool = pa.default_memory_pool()
        arrow_pool = {
            "backend": pool.backend_name,
            "allocated_mb": pool.bytes_allocated() / 1e6,
            "max_mb": pool.max_memory() / 1e6 if pool.max_memory() is not None else None,
        }
    reader.close()
    cold_us = lat[:cold] * 1e6
    cold_med, cold_p95 = median_p95(cold_us)
    warm_med, warm_p95 = median_p95(lat[cold:] * 1e6)
    n_warm = max(0, len(picks) - cold)

    def grow(key: str, end: dict[str, int] = mem_end) -> float | None:
        return (end[key] - mem_open[key]) / 1024 if key in end and key in mem_open else None

    return {
        "open_ms": open_s * 1e3,
        "cold_reads": min(cold, len(picks)),
        "cold_median_us": cold_med,
        "cold_p95_us": cold_p95,
        "cold_p99_us": float(np.percentile(cold_us, 99)) if cold_us.size else None,
        "cold_max_us": float(cold_us.max()) if cold_us.size else None,
        "cold_mean_us": float(cold_us.mean()) if cold_us.size else None,
        "cold_scans_per_s": min(cold, len(picks)) / t_cold if t_cold else None,
        "cold_disk_read_mb": None if io_cold is None else io_cold / 1e6,
        "warm_reads": n_warm,
        "warm_median_us": warm_med,
        "warm_p95_us": warm_p95,
        "warm_scans_per_s": n_warm / t_warm if t_warm else None,
        "reads_total": len(picks),
        "rss_mb_before_open": mem0.get("VmRSS", 0) / 1024,
        "rss_mb_after_open": mem_open.get("VmRSS", 0) / 1024,
        "rss_mb_after_reads": mem_end.get("VmRSS", 0) / 1024,
        "rss_growth_mb": grow("VmRSS"),
        "rss_anon_growth_mb": grow("RssAnon"),
        "rss_file_growth_mb": grow("RssFile"),
        "rss_growth_mb_after_cold_reads": grow("VmRSS", mem_cold),
        "arrow_pool": arrow_pool,
    }


def verify(name: str, root: Path, fleet: list[Drive], n: int = 200) -> None:
    reader = open_reader(name, root)
    try:
        assert reader.counts == [dr.n for dr in fleet], "scan counts differ"
        for d, i in random_picks(reader.counts, n, seed=12345):
            dr = fleet[d]
            a, b = dr.offsets[i], dr.offsets[i + 1]
            pts, feats, stamp, coarse, gt = reader.read(d, i)
            assert np.array_equal(pts, dr.points[a:b]), f"{name}: points of {d}/{i}"
            assert np.array_equal(feats, dr.features[a:b]), f"{name}: features of {d}/{i}"
            assert stamp == dr.stamps[i], f"{name}: stamp of {d}/{i}"
            assert np.array_equal(coarse, dr.coarse[i]) and np.array_equal(gt, dr.gt[i])
    finally:
        reader.close()


def installed(name: str) -> bool:
    pkg = PACKAGE.get(name)
    if pkg is None:
        return True
    try:
        __import__(pkg)
    except ImportError:
        return False
    return True


def bench_candidate(
    name: str, fleet: list[Drive], work: Path, args: argparse.Namespace
) -> dict[str, Any]:
    root = work / name
    root.mkdir()
    write = writer_for(name, args)
    times = []
    for d, drive in enumerate(fleet):
        out = root / f"drive_{d:03d}"
        out.mkdir()
        t = time.perf_counter()
        write(drive, out)
        times.append(time.perf_counter() - t)
    size, alloc, files = disk_usage(root)
    n_scans = sum(dr.n for dr in fleet)
    drop_cache(root)
    cmd = [sys.executable, "-m", "bench.perf.store_formats", "--worker", name, "--root", str(root)]
    cmd += ["--reads", str(args.reads), "--cold-reads", str(args.cold_reads)]
    cmd += ["--seed", str(args.seed)]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{name} reader process failed:\n{proc.stderr}")
    reads = json.loads(proc.stdout.strip().splitlines()[-1])
    verify(name, root, fleet)
    w_med, w_p95 = median_p95(np.asarray(times) * 1e3)
    row = {
        "candidate": name,
        "write_ms_per_drive_median": w_med,
        "write_ms_per_drive_p95": w_p95,
        "write_s_total": float(np.sum(times)),
        "bytes_per_scan": size / n_scans,
        "allocated_bytes_per_scan": alloc / n_scans,
        "files_per_drive": files / len(fleet),
        **reads,
    }
    if not args.keep:
        shutil.rmtree(root)
    return row


def _f(v: Any, fmt: str) -> str:
    return "n/a" if v is None else format(v, fmt)


def print_table(rows: list[dict[str, Any]], raw: float) -> None:
    header = [
        "candidate",
        "write ms/drive",
        "B/scan (alloc)",
        "files/drive",
        "cold med / p95 µs",
        "cold disk MB",
        "warm med / p95 µs",
        "warm scans/s",
        "RSS growth MB (anon / file)",
        "open ms",
    ]
    cells = [
        [
            r["candidate"],
            _f(r["write_ms_per_drive_median"], ".1f"),
            f"{r['bytes_per_scan']:.0f} ({r['allocated_bytes_per_scan']:.0f})",
            _f(r["files_per_drive"], ".0f"),
            f"{_f(r['cold_median_us'], '.0f')} / {_f(r['cold_p95_us'], '.0f')}",
            _f(r["cold_disk_read_mb"], ".1f"),
            f"{_f(r['warm_median_us'], '.1f')} / {_f(r['warm_p95_us'], '.1f')}",
            _f(r["warm_scans_per_s"], ".0f"),
            f"{_f(r['rss_growth_mb'], '+.1f')} ({_f(r['rss_anon_growth_mb'], '+.1f')} / "
            f"{_f(r['rss_file_growth_mb'], '+.1f')})",
            _f(r["open_ms"], ".0f"),
        ]
        for r in rows
    ]
    print(markdown_table(header, cells))
    print(f"(raw payload {raw:.0f} B/scan: points + features + stamp + two poses)")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 drives x 200 scans, 4000 reads")
    ap.add_argument("--drives", type=int, default=None, help="drives in the fleet (default 24)")
    ap.add_argument("--scans", type=int, default=None, help="scans per drive (default 650)")
    ap.add_argument("--min-points", type=int, default=80, help="fewest points a scan has")
    ap.add_argument("--max-points", type=int, default=420, help="most points a scan has")
    ap.add_argument("--reads", type=int, default=None, help="random scans read (default 20000)")
    ap.add_argument(
        "--cold-reads",
        type=int,
        default=None,
        help="of those, the first ones timed from a cold page cache (default 5000)",
    )
    ap.add_argument("--seed", type=int, default=0, help="fleet and pick seed")
    ap.add_argument(
        "--candidates", nargs="+", default=list(CANDIDATES), choices=CANDIDATES, metavar="NAME"
    )
    ap.add_argument("--parquet-group", type=int, default=16, help="scans per Parquet row group")
    ap.add_argument("--zarr-chunk", type=int, default=8192, help="points per zarr chunk")
    ap.add_argument("--workdir", type=Path, default=None, help="where the stores go (a temp dir)")
    ap.add_argument("--keep", action="store_true", help="keep the stores written")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--root", type=Path, default=None, help=argparse.SUPPRESS)
    add_json_arg(ap, "store_formats")
    args = ap.parse_args(argv)
    args.drives = args.drives or (4 if args.quick else 24)
    args.scans = args.scans or (200 if args.quick else 650)
    args.reads = args.reads or (4000 if args.quick else 20000)
    args.cold_reads = min(args.reads, args.cold_reads or (1000 if args.quick else 5000))

    if args.worker:
        print(json.dumps(worker(args.worker, args.root, args.reads, args.cold_reads, args.seed)))
        return

    t = time.perf_counter()
    fleet = [
        make_drive(d, args.scans, args.min_points, args.max_points, args.seed)
        for d in range(args.drives)
    ]
    n_scans = sum(dr.n for dr in fleet)
    n_points = sum(len(dr.points) for dr in fleet)
    raw = (n_points * 20 + n_scans * (8 + 2 * 128)) / n_scans
    print(
        f"fleet: {args.drives} drives x {args.scans} scans, {n_points / n_scans:.0f} points/scan "
        f"on average ({args.min_points}-{args.max_points}), made in {time.perf_counter() - t:.1f} s"
    )
    print(
        f"reads: {args.reads} seeded random scans across all drives in a fresh process per "
        f"store, the first {args.cold_reads} from a cold page cache"
    )
    rows, skipped = [], []
    tmp = tempfile.mkdtemp(prefix="direg_store_formats_", dir=args.workdir)
    try:
        for name in args.candidates:
            if not installed(name):
                print(f"  {name}: {PACKAGE[name]} not installed, skipped", flush=True)
                skipped.append(name)
                continue
            t = time.perf_counter()
            rows.append(bench_candidate(name, fleet, Path(tmp), args))
            print(f"  {name}: done in {time.perf_counter() - t:.1f} s", flush=True)
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            print(f"stores kept in {tmp}")
    print_table(rows, raw)
    versions = {"numpy": np.__version__}
    for pkg in ("pyarrow", "zarr"):
        try:
            versions[pkg] = __import__(pkg).__version__
        except ImportError:
            versions[pkg] = None
    write_json(
        args,
        {"candidates": rows, "skipped": skipped},
        fleet={
            "drives": args.drives,
            "scans_per_drive": args.scans,
            "scans": n_scans,
            "points": n_points,
            "raw_bytes_per_scan": raw,
        },
        versions=versions,
    )


if __name__ == "__main__":
    main()
