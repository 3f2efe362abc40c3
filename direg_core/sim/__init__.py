"""direg_core.sim: a seeded 2-D radar world and a fleet of crowdsourced drives through it.

``simulate_world(cfg) -> World``, ``simulate_drives(cfg, world) -> list[list[Scan]]`` (in memory),
``simulate(cfg, out_dir, storage) -> SimSummary`` (bags, metadata, PNG; ``direg simulate``).
"""

from direg_core.sim.config import SimConfig
from direg_core.sim.drives import SimDrive, simulate_drives, simulate_fleet
from direg_core.sim.scene import World
from direg_core.sim.world import simulate_world

__all__ = ["SimConfig", "SimDrive", "World", "simulate_drives", "simulate_fleet", "simulate_world"]
