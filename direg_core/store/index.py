"""`direg index`: recordings -> a scan store, in parallel worker processes, resumable.

Each recording is read by one worker (``BagReader`` with its skip-and-count rules, the coarse
pose topic required) and streamed into its own drive folder, which appears in the store only when
complete. A recording already in the store (same drive name, same size and modification time) is
skipped, so indexing again with more recordings adds only the new ones, and a run stopped by
Ctrl-C or SIGKILL is completed by the next. At the end the pairs are mined into the store and
``STORE/report.json`` lists every recording: scans kept, messages skipped by reason, status.
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from direg_core.config import DataConfig
from direg_core.config_io import from_dict
from direg_core.errors import DiregInputError
from direg_core.io.bags import BagError, BagReader, RecordingReport, drive_name, find_bags
from direg_core.store.pairs import mine_store
from direg_core.store.scan_store import (
    REPORT_FILE,
    DriveWriter,
    ScanStore,
    remove_partials,
    write_json,
)


def fingerprint(bag: Path) -> list[Any]:
    """What identifies a recording's content cheaply: its files' names, sizes and mtimes."""
    files = [bag] if bag.is_file() else sorted(p for p in bag.rglob("*") if p.is_file())
    return [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in files]


def index_one(bag: str, name: str, root: str, data: dict[str, Any], strict: bool) -> dict[str, Any]:
    """Read one recording into drive ``name`` of the store at ``root``; its report as a dict.

    Runs in a worker process: arguments and result are plain data."""
    from direg_core.threads import limit_threads

    limit_threads(1)  # one recording per worker: the workers are the parallelism
    path = Path(bag)
    cfg = from_dict(DataConfig, data, "data")
    reader = BagReader.from_config(cfg, path, strict=strict, require_coarse=True)
    writer: DriveWriter | None = None
    try:
        for scan in reader.read_drive(path):
            scan.drive = name
            if writer is None:
                writer = DriveWriter(Path(root), name)
            writer.add(scan)
        report = reader.reports[str(path)]
    except (BagError, DiregInputError) as e:  # strict, or a scan the store cannot hold
        if writer is not None:
            writer.abort()
        report = RecordingReport(str(path), name, status="skipped", reason=str(e))
        return dataclasses.asdict(report)
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    report.drive = name
    if writer is None:
        if report.status != "skipped":
            report.status, report.reason = "skipped", report.reason or "no usable scan"
    else:
        meta = {"source": str(path.resolve()), "fingerprint": fingerprint(path)}
        writer.commit({**meta, "report": dataclasses.asdict(report)})
    return dataclasses.asdict(report)


@dataclass
class IndexSummary:
    """What one ``index_recordings`` run did; ``str()`` is the one line ``direg index`` ends
    with."""

    store: Path
    reports: list[dict[str, Any]]
    already: int
    pairs: dict[str, int]
    elapsed_s: float
    scans_total: int

    @property
    def problems(self) -> int:
        """Recordings not ok plus messages skipped, over this run."""
        return sum((r["status"] != "ok") + sum(r["skipped"].values()) for r in self.reports)

    def __str__(self) -> str:
        n = {s: sum(r["status"] == s for r in self.reports) for s in ("ok", "partial", "skipped")}
        kept = sum(r["scans"] for r in self.reports)
        skipped = sum(sum(r["skipped"].values()) for r in self.reports)
        pairs = " / ".join(f"{k} {v}" for k, v in self.pairs.items())
        return (
            f"indexed {len(self.reports)} recordings ({n['ok']} ok, {n['partial']} partial, "
            f"{n['skipped']} skipped; {self.already} already in the store): {kept} scans kept, "
            f"{skipped} messages skipped in {self.elapsed_s:.1f} s; store: {self.scans_total} "
            f"scans, pairs {pairs} -> {self.store}"
        )


def _plan(bags: Sequence[Path], store: ScanStore) -> tuple[list[tuple[Path, str]], int]:
    """(recording, drive name) to index, and how many are already in the store."""
    indexed = {d.name: d.meta for d in store.drives}
    todo: list[tuple[Path, str]] = []
    names: set[str] = set()
    already = 0
    for bag in bags:
        name, src = drive_name(bag), str(bag.resolve())
        other = indexed.get(name, {}).get("source", src) != src
        if other or name in names:
            # Two recordings of one name (car1/drive_0, car2/drive_0): the path tells them apart.
            name = f"{name}-{hashlib.sha1(src.encode()).hexdigest()[:8]}"
        meta = indexed.get(name)
        if meta is not None and meta.get("fingerprint") == fingerprint(bag):
            already += 1
            continue
        names.add(name)
        todo.append((bag, name))
    return todo, already


def index_recordings(
    paths: Sequence[str | Path],
    out: str | Path,
    data: DataConfig,
    *,
    workers: int = 0,
    strict: bool = False,
    progress: bool = True,
) -> IndexSummary:
    """Index ``paths`` (recordings or folders of them) into the store ``out`` (made if new),
    mine its pairs with ``data.mining`` and write ``report.json``. ``workers``: processes
    (0: one per available core, at most one per recording)."""
    from direg_core.threads import plan_workers

    t0 = time.perf_counter()
    bags = find_bags(list(paths))
    store = ScanStore.create(out)
    remove_partials(store.root)
    todo, already = _plan(bags, store)
    data_dict = dataclasses.asdict(data)
    reports: list[dict[str, Any]] = []
    n_workers = plan_workers(workers, len(todo))
    bar = tqdm(total=len(todo), desc="index", unit="rec", disable=not progress, dynamic_ncols=True)
    scans = 0

    def done(r: dict[str, Any]) -> None:
        nonlocal scans
        reports.append(r)
        scans += r["scans"]
        bar.update(1)
        bar.set_postfix_str(f"scans={scans}")

    try:
        if n_workers <= 1:
            for bag, name in todo:
                done(index_one(str(bag), name, str(store.root), data_dict, strict))
        else:
            with ProcessPoolExecutor(n_workers) as pool:
                futures = [
                    pool.submit(index_one, str(b), n, str(store.root), data_dict, strict)
                    for b, n in todo
                ]
                for fut in as_completed(futures):
                    done(fut.result())
    finally:
        bar.close()
    order = {str(b): k for k, (b, _) in enumerate(todo)}
    reports.sort(key=lambda r: order.get(r["path"], 0))
    store = ScanStore(store.root)  # the drives this run added
    pairs = mine_store(store, data.mining) if len(store) else {}
    summary = IndexSummary(
        store.root, reports, already, pairs, time.perf_counter() - t0, len(store)
    )
    earlier = [
        {**d.meta.get("report", {}), "indexed_earlier": True}
        for d in store.drives
        if d.name not in {r["drive"] for r in reports}
    ]
    write_json(
        store.root / REPORT_FILE,
        {
            "summary": str(summary),
            "recordings": reports + earlier,
            "pairs": pairs,
            "scans": len(store),
            "workers": n_workers,
            "elapsed_s": summary.elapsed_s,
        },
    )
    return summary
