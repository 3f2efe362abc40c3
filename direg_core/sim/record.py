"""`direg simulate`: world + fleet -> one ROS 2 bag per drive, a metadata JSON, a PNG, statistics.

Bags hold /radar/points (PointCloud2 x, y, z, rcs, v_r in frame 'radar'), /gnss/odom (the coarse
pose), /ground_truth/odom (evaluation only) and the radar mount on /tf_static; they are written
by the project's one bag writer (``direg_core.io.bag_writer.write_drive_bag``).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from direg_core.config import DiregConfig, PairMiningConfig
from direg_core.errors import DiregInputError
from direg_core.sim.config import SimConfig
from direg_core.sim.drives import SimDrive, simulate_fleet
from direg_core.sim.plot import plot_world
from direg_core.sim.scene import World
from direg_core.sim.world import simulate_world

META_FILE = "sim_meta.json"
WORLD_PNG = "world.png"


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


def pair_report(drives: list[SimDrive], mining: PairMiningConfig) -> tuple[str, dict[str, Any]]:
    """Pair statistics per split (pairs, distances, GNSS prior error, overlap at 1 m)."""
    from direg_core.io.pairs import format_pair_statistics, mine_pairs, pair_statistics

    scans = [s for d in drives for s in d.scans]
    stats = pair_statistics(mine_pairs(scans, mining), overlap_radius=1.0)
    return format_pair_statistics(stats), {k: dataclasses.asdict(v) for k, v in stats.items()}


def simulate(
    cfg: DiregConfig | SimConfig,
    out_dir: str | Path,
    storage: Literal["mcap", "sqlite3"] | None = None,
    world: World | None = None,
) -> SimSummary:
    """Simulate the world and every drive of ``cfg`` and record them under ``out_dir``.

    Writes ``<out_dir>/<drive>/`` (one rosbag2 per drive), ``<out_dir>/sim_meta.json`` (seed,
    config, drives, timings) and ``<out_dir>/world.png``. ``storage`` overrides
    ``cfg.sim.storage``. Pair statistics use ``cfg.data.mining`` (defaults for a bare SimConfig).
    """
    sim = cfg.sim if isinstance(cfg, DiregConfig) else cfg
    mining = cfg.data.mining if isinstance(cfg, DiregConfig) else PairMiningConfig()
    storage = storage or sim.storage
    if storage not in ("mcap", "sqlite3"):
        raise DiregInputError(f"storage must be 'mcap' or 'sqlite3', got {storage!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    world = world or simulate_world(sim)
    timings["world"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    drives = simulate_fleet(sim, world)
    timings["drives"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    config = dataclasses.asdict(sim)
    bags = []
    for d in drives:
        meta = dict(generator="direg simulate", seed=sim.seed, drive=drive_info(d), sim=config)
        bags.append(write_drive(out / d.name, d, meta, storage))
    timings["bags"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    png = plot_world(world, drives, out / WORLD_PNG)
    timings["plot"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    table, stats = pair_report(drives, mining)
    timings["pairs"] = time.perf_counter() - t0

    counts = np.array([len(s) for d in drives for s in d.scans])
    dps = dict(
        mean=float(counts.mean()),
        p5=float(np.percentile(counts, 5)),
        p95=float(np.percentile(counts, 95)),
    )
    infos = [drive_info(d) for d in drives]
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
