"""`direg simulate`: world + fleet -> one ROS 2 bag per drive, a metadata JSON, a PNG, statistics.

Bags hold /radar/points (PointCloud2 x, y, z, rcs, v_r in frame 'radar'), /gnss/odom (the coarse
pose), /ground_truth/odom (evaluation only) and the radar mount on /tf_static; they are written
by the project's one bag writer (``direg_core.io.bag_writer.write_drive_bag``).

Each drive is simulated and written by one job (``run_drive``), in ``workers`` processes or, for
``workers=1``, in this process. A job hands back only a light ``DriveResult``: the drive's
trajectory and pose-only scans (no points, no detection labels), its detection counts and its
bag. So the main process never holds the fleet's points: its memory grows with scans, not with
points times drives. A drive depends on (seed, world, drive index) only, so the bags are the same
byte for byte whatever the worker count.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from direg_core.cloud import Scan, ScanPair
from direg_core.config import DataConfig, DiregConfig, PairMiningConfig
from direg_core.errors import DiregInputError
from direg_core.sim.config import SimConfig
from direg_core.sim.drives import SimDrive, simulate_drive
from direg_core.sim.scene import World
from direg_core.sim.world import simulate_world

META_FILE = "sim_meta.json"
WORLD_PNG = "world.png"
# The overlap column of the pair report: mean over a seeded sample of at most this many pairs per
# split (their points are read back from the bags), at this radius (m).
OVERLAP_PAIRS = 200
OVERLAP_RADIUS = 1.0


@dataclass
class SimSummary:
    """What ``simulate`` wrote and measured; ``str()`` is the report ``direg simulate`` prints."""

    out_dir: Path
    bags: list[Path]
    png: Path
    metadata: Path
    drives: list[dict[str, Any]]
    timings_s: dict[str, float]
    detections_per_scan: dict[str, float]
    pair_table: str = ""
    pair_stats: dict[str, Any] = field(default_factory=dict)

    def __str__(self) -> str:
        lines = [f"simulated {len(self.drives)} drives -> {self.out_dir}"]
        for d in self.drives:
            lines.append(
                f"  {d['name']}: {d['scans']} scans, {d['length_km']:.2f} km, "
                f"{d['duration_s']:.0f} s, route {' > '.join(d['route'])}"
            )
        dps = self.detections_per_scan
        lines.append(
            f"detections per scan: mean {dps['mean']:.0f}, 5-95 % {dps['p5']:.0f}-{dps['p95']:.0f}"
        )
        lines.append("time (s): " + ", ".join(f"{k} {v:.1f}" for k, v in self.timings_s.items()))
        lines.append(f"world plot: {self.png}")
        if self.pair_table:
            lines.append("pairs (cross-drive within data.mining radius; prior = GNSS):")
            lines.append(self.pair_table)
        return "\n".join(lines)


def write_drive(
    path: Path, drive: SimDrive, metadata: dict[str, Any], storage: Literal["mcap", "sqlite3"]
) -> Path:
    """One drive as a bag, through the io module's writer (the project's only bag writer)."""
    from direg_core.io.bag_writer import write_drive_bag

    return write_drive_bag(
        path,
        drive.scans,
        T_base_from_radar=drive.T_base_from_radar,
        storage=storage,
        metadata=metadata,
        overwrite=True,
    )


def drive_info(drive: SimDrive) -> dict[str, Any]:
    """Name, car, route, scan count, length and duration of a drive (for metadata and reports)."""
    xy = drive.base_gt[:, :2]
    return dict(
        name=drive.name,
        car=drive.car,
        route=drive.route,
        scans=len(drive.scans),
        length_km=float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum() / 1000.0),
        duration_s=float(drive.t[-1] - drive.t[0]) if len(drive.t) else 0.0,
        T_base_from_radar=drive.T_base_from_radar.tolist(),
    )


def pose_only(scan: Scan) -> Scan:
    """``scan`` without its points and features (shape (0, 3)): stamp, drive, index and poses."""
    return Scan(
        points=np.zeros((0, 3)),
        feature_names=scan.feature_names,
        stamp_ns=scan.stamp_ns,
        frame_id=scan.frame_id,
        T_map_from_sensor_coarse=scan.T_map_from_sensor_coarse,
        T_map_from_sensor_gt=scan.T_map_from_sensor_gt,
        drive=scan.drive,
        index=scan.index,
    )


def light_drive(drive: SimDrive) -> SimDrive:
    """``drive`` with pose-only scans and no detection labels: what the plot and the pair
    statistics need (trajectory, GNSS track, poses), a few kB per drive instead of its points."""
    return dataclasses.replace(drive, scans=[pose_only(s) for s in drive.scans], detections=[])


@dataclass
class DriveJob:
    """What every drive job needs; a pool hands it to each worker process once (initializer)."""

    sim: SimConfig
    world: World
    out_dir: Path
    storage: Literal["mcap", "sqlite3"]


@dataclass
class DriveResult:
    """What a drive job hands back: the light drive (``light_drive``), its ``drive_info``, its
    bag, the detections of each scan and the job's timings (s: ``simulate``, ``write``)."""

    drive: SimDrive
    info: dict[str, Any]
    bag: Path
    detections_per_scan: np.ndarray
    timings_s: dict[str, float]


def run_drive(job: DriveJob, drive: int) -> DriveResult:
    """Simulate drive ``drive`` of ``job``, write its bag and return its light summary."""
    t0 = time.perf_counter()
    d = simulate_drive(job.sim, job.world, drive)
    t1 = time.perf_counter()
    info = drive_info(d)
    meta = dict(
        generator="direg simulate", seed=job.sim.seed, drive=info, sim=dataclasses.asdict(job.sim)
    )
    bag = write_drive(job.out_dir / d.name, d, meta, job.storage)
    t2 = time.perf_counter()
    return DriveResult(
        drive=light_drive(d),
        info=info,
        bag=bag,
        detections_per_scan=np.array([len(s) for s in d.scans], dtype=np.int64),
        timings_s=dict(simulate=t1 - t0, write=t2 - t1),
    )


_JOB: DriveJob | None = None  # a worker process's job, set once by _init_worker


def _init_worker(job: DriveJob) -> None:
    """Pool initializer: keep the job (world included: unpickling the ~2 MB default world takes
    ~1 ms where rebuilding it takes ~130 ms) and cap the BLAS / OpenMP pools at one thread, the
    processes being the parallelism."""
    from threadpoolctl import threadpool_limits

    global _JOB
    _JOB = job
    threadpool_limits(limits=1)


def _pool_drive(drive: int) -> DriveResult:
    assert _JOB is not None, "_pool_drive runs in a pool started with _init_worker"
    return run_drive(_JOB, drive)


def _pool_context() -> multiprocessing.context.BaseContext:
    """forkserver (else spawn), never fork: the parent may have imported torch (``direg demo``)
    or started ROS / OpenMP threads, and a forked child of a threaded process can deadlock."""
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")


def record_fleet(job: DriveJob, num_drives: int, workers: int = 1) -> list[DriveResult]:
    """``run_drive`` for drives 0 .. num_drives - 1, in drive order; ``workers`` > 1 runs them in
    that many processes (at most one per drive), 1 in this process. A tqdm bar counts drives."""
    results: list[DriveResult | None] = [None] * num_drives
    workers = max(1, min(workers, num_drives))
    with tqdm(total=num_drives, desc="simulate", unit="drive") as bar:
        if workers == 1:
            for k in range(num_drives):
                results[k] = run_drive(job, k)
                bar.update()
        else:
            with ProcessPoolExecutor(
                max_workers=workers,
                mp_context=_pool_context(),
                initializer=_init_worker,
                initargs=(job,),
            ) as pool:
                futures = {pool.submit(_pool_drive, k): k for k in range(num_drives)}
                try:
                    for f in as_completed(futures):
                        results[futures[f]] = f.result()
                        bar.update()
                except BaseException:
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise
    assert all(r is not None for r in results)
    return [r for r in results if r is not None]


def _sample(pairs: list[ScanPair], n: int, rng: np.random.Generator) -> list[ScanPair]:
    if len(pairs) <= n:
        return list(pairs)
    return [pairs[i] for i in sorted(rng.choice(len(pairs), n, replace=False).tolist())]


def read_points(bag: Path, stamps: set[int]) -> dict[int, np.ndarray]:
    """Points (sensor frame) of the scans of ``bag`` stamped ``stamps`` (ns): only those
    messages are decoded, the rest of the bag is skipped undecoded."""
    from rosbags.highlevel import AnyReader

    from direg_core.io.pointcloud2 import pointcloud2_to_scan
    from direg_core.io.pointcloud2_encode import default_typestore

    topic = DataConfig().points_topic  # the topic write_drive_bag writes by default
    out: dict[int, np.ndarray] = {}
    reader = AnyReader([bag], default_typestore=default_typestore())
    reader.open()
    try:
        conns = [c for c in reader.connections if c.topic == topic]
        for conn, t, raw in reader.messages(connections=conns):
            if t in stamps and t not in out:
                msg = reader.deserialize(raw, conn.msgtype)
                out[t] = pointcloud2_to_scan(msg, (), allow_empty=True).points
    finally:
        reader.close()
    missing = stamps - out.keys()
    if missing:
        raise DiregInputError(f"bag {bag} has no {topic} message at {min(missing)} ns")
    return out


def _with_points(
    splits: dict[str, list[ScanPair]], bags: Mapping[str, Path]
) -> dict[str, list[ScanPair]]:
    """The pairs with every scan's points read back from its drive's bag."""
    wanted: dict[str, set[int]] = {}
    for pairs in splits.values():
        for p in pairs:
            for s in (p.source, p.target):
                wanted.setdefault(s.drive, set()).add(s.stamp_ns)
    points = {
        (drive, t): pts
        for drive in sorted(wanted)
        for t, pts in read_points(bags[drive], wanted[drive]).items()
    }

    def full(s: Scan) -> Scan:
        return dataclasses.replace(
            s,
            points=points[(s.drive, s.stamp_ns)],
            features=np.zeros((0, 0), np.float32),
            feature_names=(),
        )

    return {
        name: [dataclasses.replace(p, source=full(p.source), target=full(p.target)) for p in pairs]
        for name, pairs in splits.items()
    }


def pair_report(
    scans: Sequence[Scan],
    mining: PairMiningConfig,
    bags: Mapping[str, Path] | None = None,
    *,
    overlap_pairs: int = OVERLAP_PAIRS,
    seed: int = 0,
) -> tuple[str, dict[str, Any]]:
    """Pair statistics per split: pairs, distances, GNSS prior error, overlap at 1 m.

    Mining, distances and prior errors need poses only, so ``scans`` may be pose-only
    (``pose_only``) and every mined pair counts. The overlap column is the mean over a seeded
    sample (``seed``) of at most ``overlap_pairs`` pairs per split, with the points of their scans
    read back from ``bags`` (drive name -> bag) or, without ``bags``, taken from ``scans``.
    """
    from direg_core.io.pairs import format_pair_statistics, mine_pairs, pair_statistics

    splits = mine_pairs(scans, mining)
    stats = pair_statistics(splits)
    sample = {
        name: _sample(pairs, overlap_pairs, np.random.default_rng([seed, 8, k]))
        for k, (name, pairs) in enumerate(splits.items())
    }
    if bags is not None:
        sample = _with_points(sample, bags)
    overlap = pair_statistics(sample, overlap_radius=OVERLAP_RADIUS)
    stats = {
        name: dataclasses.replace(s, overlap_mean=overlap[name].overlap_mean)
        for name, s in stats.items()
    }
    return format_pair_statistics(stats), {k: dataclasses.asdict(v) for k, v in stats.items()}


def simulate(
    cfg: DiregConfig | SimConfig,
    out_dir: str | Path,
    storage: Literal["mcap", "sqlite3"] | None = None,
    world: World | None = None,
    workers: int = 1,
) -> SimSummary:
    """Simulate the world and every drive of ``cfg`` and record them under ``out_dir``.

    Writes ``<out_dir>/<drive>/`` (one rosbag2 per drive), ``<out_dir>/sim_meta.json`` (seed,
    config, drives, timings) and ``<out_dir>/world.png``. ``storage`` overrides
    ``cfg.sim.storage``. Pair statistics use ``cfg.data.mining`` (defaults for a bare SimConfig);
    their overlap column is measured on a sample of pairs (``pair_report``).

    ``workers``: processes that simulate and write the drives (at most one per drive); 1 runs them
    in this process, < 1 one per available core. The output is the same for any count. Workers
    start by forkserver (else spawn), so a script calling this with ``workers`` > 1 needs the
    usual ``if __name__ == "__main__":`` guard.
    """
    from direg_core.sim.plot import plot_world  # matplotlib: not for the workers' imports
    from direg_core.threads import available_cores

    sim = cfg.sim if isinstance(cfg, DiregConfig) else cfg
    mining = cfg.data.mining if isinstance(cfg, DiregConfig) else PairMiningConfig()
    storage = storage or sim.storage
    if storage not in ("mcap", "sqlite3"):
        raise DiregInputError(f"storage must be 'mcap' or 'sqlite3', got {storage!r}")
    n = sim.fleet.num_drives
    if n < 1:
        raise DiregInputError(f"sim.fleet.num_drives must be >= 1, got {n}")
    workers = max(1, min(available_cores() if workers < 1 else workers, n))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    world = world or simulate_world(sim)
    timings["world"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    results = record_fleet(DriveJob(sim, world, out, storage), n, workers)
    timings["drives"] = time.perf_counter() - t0
    timings["simulate_sum"] = sum(r.timings_s["simulate"] for r in results)
    timings["write_sum"] = sum(r.timings_s["write"] for r in results)

    t0 = time.perf_counter()
    png = plot_world(world, [r.drive for r in results], out / WORLD_PNG)
    timings["plot"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    table, stats = pair_report(
        [s for r in results for s in r.drive.scans],
        mining,
        {r.info["name"]: r.bag for r in results},
        seed=sim.seed,
    )
    timings["pairs"] = time.perf_counter() - t0

    counts = np.concatenate([r.detections_per_scan for r in results])
    dps = dict(
        mean=float(counts.mean()),
        p5=float(np.percentile(counts, 5)),
        p95=float(np.percentile(counts, 95)),
    )
    infos = [r.info for r in results]
    bags = [r.bag for r in results]
    config = dataclasses.asdict(sim)
    meta_path = out / META_FILE
    meta_path.write_text(
        json.dumps(
            dict(
                generator="direg simulate",
                seed=sim.seed,
                storage=storage,
                sim=config,
                world=dict(
                    road_km=world.length / 1000.0,
                    scatterers=len(world.static),
                    roads=[dict(name=r.name, kind=r.kind, length_m=r.length) for r in world.roads],
                ),
                drives=infos,
                bags=[str(b.relative_to(out)) for b in bags],
                detections_per_scan=dps,
                pair_stats=stats,
                workers=workers,
                timings_s=timings,
            ),
            indent=2,
            default=str,
        )
    )
    return SimSummary(
        out_dir=out,
        bags=bags,
        png=png,
        metadata=meta_path,
        drives=infos,
        timings_s=timings,
        detections_per_scan=dps,
        pair_table=table,
        pair_stats=stats,
    )
