"""Oxford Radar RobotCar (tiny): 11 consecutive Navtech scans with composable GT odometry.

Data: ``oxford_radar_robotcar_tiny/`` (see its PROVENANCE.md). ``derived/kstrongest_k12_z60.npz``
holds one (N, 3) float32 ``[x, y, power]`` array per scan (key ``t<timestamp_us>``, radar frame);
``derived/consecutive_pairs_gt.txt`` rows ``dst_ts src_ts x y yaw`` give SE(2)
``T_dst_from_src``: ``p_D = R(yaw) p_S + (x, y)``, S the later scan, D the earlier one. Scans get
``T_map_from_sensor_gt`` by composing those rows from the first scan (map = scan 0's frame), so any
two scans' GT is ``inv(T_map_from_D) @ T_map_from_S``. There are no GNSS poses: priors are identity.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Literal

import numpy as np

from direg_core.cloud import Scan, ScanPair
from direg_core.errors import DiregInputError
from direg_core.io.pairs import make_pair
from direg_core.transforms import se2

DRIVE = "oxford_2019-01-10-11-46-21"
SCANS_NPZ = "derived/kstrongest_k12_z60.npz"
PAIRS_GT = "derived/consecutive_pairs_gt.txt"
# 400 azimuths per Navtech sweep (0.9 degree encoder steps), from PROVENANCE.md
NAVTECH_AZIMUTHS = 400


def read_consecutive_gt(path: str | Path) -> dict[tuple[int, int], np.ndarray]:
    """``{(dst_ts, src_ts): T_dst_from_src}`` from ``consecutive_pairs_gt.txt`` (µs stamps)."""
    p = Path(path)
    if not p.is_file():
        raise DiregInputError(f"Oxford GT file {p} not found")
    rows = np.loadtxt(p, comments="#", ndmin=2, dtype=np.float64)
    if rows.shape[1] != 5:
        raise DiregInputError(
            f"{p}: expected 5 columns (dst_ts src_ts x y yaw), got {rows.shape[1]}"
        )
    # stamps are 16 digits: re-read them as integers, float64 would round the last one
    ints = np.loadtxt(p, comments="#", ndmin=2, dtype=np.int64, usecols=(0, 1))
    return {(int(d), int(s)): se2(x, y, yaw) for (d, s), (_, _, x, y, yaw) in zip(ints, rows)}


def load_oxford_scans(root: str | Path, feature_name: str = "rcs") -> list[Scan]:
    """The scans in time order: points (x, y, 0), feature ``feature_name`` = power, GT poses.

    A scan after a missing consecutive GT row has no GT pose (the chain is broken there).
    """
    root = Path(root)
    npz_path, ts_path = root / SCANS_NPZ, root / "radar.timestamps"
    for f in (npz_path, ts_path):
        if not f.is_file():
            raise DiregInputError(f"Oxford data file {f} not found (root {root})")
    stamps = [
        int(line.split()[0])
        for line in ts_path.read_text().splitlines()
        if line.strip() and (len(line.split()) < 2 or line.split()[1] == "1")
    ]
    gt = read_consecutive_gt(root / PAIRS_GT)
    scans: list[Scan] = []
    T_map: np.ndarray | None = np.eye(4)
    with np.load(npz_path) as npz:
        for k, ts in enumerate(stamps):
            key = f"t{ts}"
            if key not in npz.files:
                raise DiregInputError(f"{npz_path} has no scan '{key}' listed in {ts_path}")
            arr = npz[key]
            if k > 0:
                step = gt.get((stamps[k - 1], ts))
                T_map = None if T_map is None or step is None else T_map @ step
            scans.append(
                Scan(
                    points=arr[:, :2].astype(np.float64),
                    features=arr[:, 2:3],
                    feature_names=(feature_name,),
                    stamp_ns=ts * 1000,
                    frame_id="radar",
                    T_map_from_sensor_gt=None if T_map is None else T_map.copy(),
                    drive=DRIVE,
                    index=k,
                )
            )
    return scans


def oxford_pairs(scans: list[Scan], max_gap: int = 1) -> list[ScanPair]:
    """All pairs (source = scan i + gap, target = scan i) for gap 1..max_gap, GT composed."""
    if max_gap < 1:
        raise DiregInputError(f"max_gap must be >= 1, got {max_gap}")
    return [
        make_pair(scans[i + g], scans[i])
        for g in range(1, max_gap + 1)
        for i in range(len(scans) - g)
    ]


def sparsify_scan(
    scan: Scan,
    *,
    method: Literal["kstrongest", "random"] = "kstrongest",
    k: int = 1,
    azimuth_bins: int = NAVTECH_AZIMUTHS,
    num_points: int = 300,
    feature: str = "rcs",
    seed: int = 0,
) -> Scan:
    """An automotive-like sparse copy: the ``k`` strongest points per azimuth bin (by
    ``feature``; k = 1 over 400 bins leaves <= 400 points), or ``num_points`` random ones (seeded).
    """
    n = len(scan)
    if method == "kstrongest":
        if k < 1 or azimuth_bins < 1:
            raise DiregInputError(f"k and azimuth_bins must be >= 1, got {k}, {azimuth_bins}")
        az = np.arctan2(scan.points[:, 1], scan.points[:, 0])
        bins = np.floor((az + np.pi) / (2 * np.pi) * azimuth_bins).astype(np.int64) % azimuth_bins
        order = np.lexsort((-scan.feature(feature), bins))  # by bin, strongest first
        sorted_bins = bins[order]
        first = np.searchsorted(sorted_bins, sorted_bins, side="left")
        keep = np.sort(order[np.arange(n) - first < k])
    elif method == "random":
        rng = np.random.default_rng(seed)
        keep = np.sort(rng.choice(n, size=min(num_points, n), replace=False))
    else:
        raise DiregInputError(f"method must be 'kstrongest' or 'random', got {method!r}")
    return replace(scan, points=scan.points[keep], features=scan.features[keep])
