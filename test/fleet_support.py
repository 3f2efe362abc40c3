"""A tiny fleet for tests: drives along one shared synthetic road, as ROS 2 bags or a store."""

from __future__ import annotations

import numpy as np

from direg_core.cloud import Scan
from direg_core.transforms import apply, invert, se2

T0 = 1_700_000_000 * 10**9
PERIOD = 300_000_000  # ns between scans


def _world() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    x = rng.uniform(-20, 140, 900)
    pts = np.c_[x, np.where(rng.random(900) < 0.5, -6.0, 7.0) + rng.normal(0, 0.05, 900)]
    pts = np.vstack([pts, rng.uniform([-20, -15], [140, 15], (250, 2))])
    return np.c_[pts, np.zeros(len(pts))], rng.uniform(0, 30, len(pts))


def road_scans(drive: str, n: int, seed: int) -> list[Scan]:
    """A drive along the x axis of one shared world (laps of 120 m), GNSS off by a per-drive
    bias."""
    world, rcs = _world()
    rng = np.random.default_rng(seed)
    bias = se2(*rng.normal(0, 1.0, 2), rng.normal(0, 0.01))
    out = []
    for i in range(n):
        T = se2(3.0 * (i % 40) + rng.uniform(-1, 1), rng.normal(0, 0.3), rng.normal(0, 0.02))
        near = np.flatnonzero(np.linalg.norm(world[:, :2] - T[:2, 3], axis=1) < 25)
        idx = rng.choice(near, min(len(near), 150), replace=False)
        pts = apply(invert(T), world[idx]).astype(np.float32).astype(np.float64)
        feats = np.c_[rcs[idx], rng.normal(0, 1, len(idx))].astype(np.float32)
        out.append(
            Scan(
                points=pts,
                features=feats,
                feature_names=("rcs", "v_r"),
                stamp_ns=T0 + 200_000_000 + i * PERIOD,
                frame_id="radar",
                T_map_from_sensor_coarse=bias @ T,
                T_map_from_sensor_gt=T,
                drive=drive,
                index=i,
            )
        )
    return out
