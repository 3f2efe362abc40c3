"""Odometry from chained relative poses against ground truth: direg over consecutive keyframes of
the held-out test tiles beside GNSS (the demo's tracks figure and its odometry table)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from direg_core.cloud import Scan
from direg_core.config import PairMiningConfig
from direg_core.errors import DiregInputError
from direg_core.evaluation.metrics import rte
from direg_core.evaluation.plots import plot_track_errors
from direg_core.io.pairs import scan_splits
from direg_core.registrar import Registrar
from direg_core.transforms import invert


def _poses(keys: list[Scan]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(GT, coarse) poses of every keyframe; a keyframe without either is an input error."""
    gt = [s.T_map_from_sensor_gt for s in keys]
    coarse = [s.T_map_from_sensor_coarse for s in keys]
    missing = [
        f"{s.drive}:{s.index}" for s, g, c in zip(keys, gt, coarse) if g is None or c is None
    ]
    if missing:
        raise DiregInputError(
            f"odometry errors need a ground-truth and a coarse pose on every keyframe; "
            f"{len(missing)} lack one (first: {', '.join(missing[:3])})"
        )
    return [g for g in gt if g is not None], [c for c in coarse if c is not None]


def odometry_errors(registrar: Registrar, keys: list[Scan]) -> dict[str, Any]:
    """Chain direg's relative poses over consecutive keyframes (the registrar carries
    ``odometry_config``: what register_node runs on a replay), anchored at the first GT pose so
    that its error is the odometry's drift, beside GNSS; errors against GT per keyframe."""
    gt, coarse = _poses(keys)
    T = gt[0].copy()
    xy, step_direg, step_gnss, refused = [T[:2, 3].copy()], [], [], 0
    for k, (prev, cur) in enumerate(zip(keys, keys[1:])):
        g_prev, g_cur = gt[k], gt[k + 1]
        # the prior of T_prev_from_cur from the coarse poses, like register_node's initial guess
        prior = invert(coarse[k]) @ coarse[k + 1]
        reg = registrar.register(cur, prev, prior)
        # a refused pose (register_node publishes none) falls back to the coarse motion
        T_rel = reg.T_target_from_source if reg.ok else prior
        refused += not reg.ok
        T_gt_rel = invert(g_prev) @ g_cur
        step_direg.append(rte(T_rel, T_gt_rel))
        step_gnss.append(rte(prior, T_gt_rel))
        T = T @ T_rel
        xy.append(T[:2, 3].copy())
    xy_gt = np.array([g[:2, 3] for g in gt])
    xy_gnss = np.array([c[:2, 3] for c in coarse])
    xy_direg = np.asarray(xy)
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy_gt, axis=0), axis=1))])
    return {
        "GT": xy_gt,
        "GNSS": xy_gnss,
        "direg": xy_direg,
        "distance_m": dist,
        "error_gnss_m": np.linalg.norm(xy_gnss - xy_gt, axis=1),
        "error_direg_m": np.linalg.norm(xy_direg - xy_gt, axis=1),
        "step_error_gnss_m": np.asarray(step_gnss),
        "step_error_direg_m": np.asarray(step_direg),
        "refused": refused,
    }


def _xy(scan: Scan) -> np.ndarray:
    T = scan.T_map_from_sensor_coarse
    return np.full(2, np.nan) if T is None else T[:2, 3]


def odometry_on_test_tiles(
    registrar: Registrar,
    scans: list[Scan],
    mining: PairMiningConfig,
    png: Path,
    max_keyframes: int = 120,
    spacing_m: float = 4.0,
) -> dict[str, Any]:
    # every scan in the held-out test tiles, so that keyframes ~4 m apart follow a stretch of road
    # the model never trained on
    by_drive: dict[str, list[Scan]] = {}
    for s, split in zip(scans, scan_splits(scans, mining)):
        has_poses = s.T_map_from_sensor_gt is not None and s.T_map_from_sensor_coarse is not None
        if split == "test" and has_poses:
            by_drive.setdefault(s.drive, []).append(s)
    tracks = {}
    for drive, ss in sorted(by_drive.items(), key=lambda kv: -len(kv[1]))[:2]:
        ss.sort(key=lambda s: s.index)
        # keyframes every ~spacing_m of coarse motion, along the first contiguous stretch
        keys = [ss[0]]
        for s in ss[1:]:
            step = np.linalg.norm(_xy(s) - _xy(keys[-1]))
            if s.index - keys[-1].index > 40 or step > 3 * spacing_m:
                break  # the drive left the test tiles: no registration spans the gap
            if step >= spacing_m:
                keys.append(s)
            if len(keys) >= max_keyframes:
                break
        if len(keys) >= 3:
            tracks[drive] = odometry_errors(registrar, keys)
    plot_track_errors(
        tracks,
        png,
        "test drives: direg odometry (config/register_node_odometry.yaml, "
        "anchored at the first GT pose) and GNSS, against GT",
    )
    return {
        d: {
            "keyframes": len(t["GT"]),
            "distance_m": float(t["distance_m"][-1]),
            "final_error_direg_m": float(t["error_direg_m"][-1]),
            "median_error_gnss_m": float(np.median(t["error_gnss_m"])),
            "median_step_error_direg_m": float(np.median(t["step_error_direg_m"])),
            "median_step_error_gnss_m": float(np.median(t["step_error_gnss_m"])),
            "refused": t["refused"],
        }
        for d, t in tracks.items()
    }
