"""Where pairs come from: the simulator, recorded bags, or the real data sets, by ``cfg.data``.

Each source ends in the same thing, ``{'train': [...], 'val': [...], 'test': [...]}`` of
``ScanPair``; training reads only coarse priors from them (``T_gt`` is for evaluation and the
supervised baseline).
"""

from __future__ import annotations

from pathlib import Path

from direg_core.cloud import Scan, ScanPair
from direg_core.config import DiregConfig
from direg_core.errors import DiregInputError

Splits = dict[str, list[ScanPair]]


def simulated_scans(cfg: DiregConfig) -> list[Scan]:
    """Every scan of the simulator's drives for ``cfg.sim`` (in memory, no bags)."""
    from direg_core.sim.drives import simulate_drives
    from direg_core.sim.world import simulate_world

    world = simulate_world(cfg.sim)
    return [s for drive in simulate_drives(cfg.sim, world) for s in drive]


def recorded_scans(cfg: DiregConfig) -> list[Scan]:
    """Every scan of the bags named by ``cfg.data.paths``."""
    from direg_core.io.bags import BagReader

    if not cfg.data.paths:
        raise DiregInputError("data.source=bags needs data.paths (bag files or folders)")
    return list(BagReader.from_config(cfg.data))


def training_pairs(cfg: DiregConfig) -> Splits:
    """Pairs per split for ``cfg.data.source``."""
    from direg_core.io.pairs import mine_pairs

    src = cfg.data.source
    if src == "sim":
        return mine_pairs(simulated_scans(cfg), cfg.data.mining)
    if src == "bags":
        return mine_pairs(recorded_scans(cfg), cfg.data.mining)
    if src == "oxford":
        from direg_core.io.datasets.oxford import load_oxford_scans, oxford_pairs

        root = Path(cfg.data.paths[0]) if cfg.data.paths else None
        if root is None:
            raise DiregInputError(
                "data.source=oxford needs data.paths: [oxford_radar_robotcar_tiny]"
            )
        pairs = oxford_pairs(load_oxford_scans(root), max_gap=3)
        # 11 scans are too few to split by place; every pair serves all three roles.
        return {"train": pairs, "val": pairs, "test": pairs}
    if src == "threedmatch":
        from direg_core.io.datasets.threedmatch import load_demo_pairs

        if not cfg.data.paths:
            raise DiregInputError("data.source=threedmatch needs data.paths: [3dmatch_demo_pairs]")
        pairs = load_demo_pairs(cfg.data.paths[0])
        return {"train": pairs, "val": pairs, "test": pairs}
    raise DiregInputError(f"unknown data.source {src!r}")
