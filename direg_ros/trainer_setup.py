"""trainer_node's set-up without ROS: the run's config from the node's parameters, the live
buffer's pairs, and the step-numbered checkpoint files it publishes."""

from __future__ import annotations

import copy
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from direg_core.cloud import Scan, ScanPair
from direg_core.config import DiregConfig
from direg_core.config_io import load_config, merge, parse_override
from direg_ros.params import TrainerNodeParams

LIVE_UNBOUNDED_STEPS = 1_000_000_000  # live runs have no planned end: the EMA stays at its start
LIVE_VAL_EVERY = 10  # live: every n-th mined pair is held out for model selection


def config_from_params(p: TrainerNodeParams, device: str) -> DiregConfig:
    """The run's ``DiregConfig``: the YAML file, the overrides, then the node's own parameters."""
    overrides: dict[str, Any] = {}
    for o in p.overrides:
        overrides = merge(overrides, parse_override(o))
    cfg = load_config(p.config or None, overrides)
    cfg.train.device = device
    cfg.train.checkpoint_every_steps = p.checkpoint_every_steps
    if p.max_steps > 0:
        cfg.train.max_steps = p.max_steps
    elif p.mode == "live":
        cfg.train.max_steps = LIVE_UNBOUNDED_STEPS
    if p.mode == "live" and cfg.train.val_every_steps <= 0:
        cfg.train.val_every_steps = p.checkpoint_every_steps
    cfg.data.points_topic, cfg.data.coarse_topic = p.points_topic, p.coarse_topic
    return cfg


def link_checkpoint(last: Path, step: int, keep: int) -> Path:
    """Hard-link ``last.pt`` as ``step_XXXXXXXX.pt`` (a unique path per publish; ``last.pt`` is
    replaced atomically, never rewritten in place, so the link keeps this step's content) and
    keep only the newest ``keep`` such files."""
    out = last.parent / f"step_{step:08d}.pt"
    out.unlink(missing_ok=True)
    try:
        os.link(last, out)
    except OSError:  # file systems without hard links
        shutil.copy2(last, out)
    for old in sorted(last.parent.glob("step_*.pt"))[:-keep]:
        old.unlink(missing_ok=True)
    return out


def mine_live_pairs(
    scans: Sequence[Scan], cfg: DiregConfig, gaps: Sequence[int]
) -> tuple[list[ScanPair], list[ScanPair]]:
    """(train, val) pairs of a live buffer: cross-drive pairs by the coarse poses, within-drive
    pairs at ``gaps``; every ``LIVE_VAL_EVERY``-th held out. No geographic split: a live buffer
    covers too little ground for tiles."""
    from direg_core.io.pairs import mine_cross_drive_pairs, mine_within_drive_pairs

    mining = copy.deepcopy(cfg.data.mining)
    mining.within_drive_gaps = [int(g) for g in gaps]
    with_pose = [s for s in scans if s.T_map_from_sensor_coarse is not None]
    pairs = mine_cross_drive_pairs(with_pose, mining) + mine_within_drive_pairs(with_pose, mining)
    val = pairs[LIVE_VAL_EVERY - 1 :: LIVE_VAL_EVERY]
    held = {id(p) for p in val}
    return [p for p in pairs if id(p) not in held], val
