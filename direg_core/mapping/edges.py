"""The registration stage of ``direg align``: which scan pairs become edges, and their poses and
covariances from the trained model, in worker processes with a progress bar."""

from __future__ import annotations

import dataclasses
import json
import re
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from direg_core.cloud import Scan, ScanPair
from direg_core.config import DiregConfig, PairMiningConfig
from direg_core.io.mining import ScanTable, cross_drive_ids, within_drive_ids
from direg_core.mapping.config import AlignConfig
from direg_core.mapping.graph import EDGE_KINDS, between, pose2, right_covariance, wrap
from direg_core.solvers.covariance import registration_covariance
from direg_core.store.scan_store import ScanStore
from direg_core.threads import available_cores, limit_threads, plan_workers
from direg_core.transforms import invert


def edge_pairs(
    table: ScanTable, mining: PairMiningConfig, cfg: AlignConfig
) -> tuple[np.ndarray, np.ndarray]:
    """((P, 2) source/target scan rows, (P,) kind codes): each drive's scans ``odometry_gaps``
    apart (odometry), then the cross-drive pairs ``mining`` finds over the whole fleet (no
    tiles), then the facing pairs of drives in opposite directions (``align.facing_ahead_m``)."""
    gaps = dataclasses.replace(mining, within_drive_gaps=list(cfg.odometry_gaps))
    found = [
        (EDGE_KINDS.index("odometry"), within_drive_ids(table, gaps, None)),
        (EDGE_KINDS.index("cross_drive"), cross_drive_ids(table, mining, None)),
    ]
    if cfg.facing_ahead_m > 0:
        facing = cross_drive_ids(table, mining, None, cfg.facing_ahead_m, facing=True)
        found.append((EDGE_KINDS.index("facing"), facing))
    kinds = np.concatenate([np.full(len(rows), code, np.int64) for code, rows in found])
    return np.concatenate([rows for _, rows in found]).reshape(-1, 2), kinds


@dataclass
class Measured:
    """Per pair: whether it registered and, where it did, its pose (x, y, yaw of
    ``T_target_from_source``), right-perturbed 3x3 covariance, inlier count, RANSAC ambiguity
    (rival support over the pose's), forward-backward cycle error (m; NaN unless checked) and
    the number of turned views that disagree with the pose (``align.views``; 0 with one); the
    reasons of the failures, counted."""

    ok: np.ndarray
    z: np.ndarray
    covariance: np.ndarray
    inliers: np.ndarray
    ambiguity: np.ndarray
    cycle_m: np.ndarray
    disagreeing: np.ndarray
    failures: Counter[str]

    PER_PAIR = ("ok", "z", "covariance", "inliers", "ambiguity", "cycle_m", "disagreeing")

    def take(self, sel: np.ndarray) -> Measured:
        """The pairs ``sel`` (mask or indices) picks; the failure counts stay the whole set's."""
        return dataclasses.replace(self, **{f: getattr(self, f)[sel] for f in self.PER_PAIR})

    def join(self, other: Measured) -> Measured:
        """These pairs, then ``other``'s."""
        per_pair = {f: np.concatenate([getattr(self, f), getattr(other, f)]) for f in self.PER_PAIR}
        return Measured(**per_pair, failures=self.failures + other.failures)


Row = tuple[bool, np.ndarray, np.ndarray, int, float, float, int, str]


class _Worker:
    """One process's registrars (one per edge kind, sharing the model) and store, built once in
    the pool's initializer."""

    registrars: dict[int, Any] = {}
    store: ScanStore | None = None
    check_cycle = False


def _start(
    checkpoint: str,
    store: str,
    device: str,
    threads: int,
    cfg: AlignConfig,
    registration: dict[str, Any] | None = None,
) -> None:
    from direg_core.registrar import STREAM_CACHE, Registrar

    limit_threads(threads)
    loaded = Registrar.from_checkpoint(checkpoint, device, registration)
    views = dataclasses.replace(loaded.cfg.registrar, views=cfg.views)
    base = Registrar(
        dataclasses.replace(loaded.cfg, registrar=views), loaded.model, device, STREAM_CACHE
    )
    odometry_views = dataclasses.replace(views, views=cfg.odometry_views)
    # Consecutive scans of a drive: their GNSS motion is good to ~0.5 m (the receiver's error is
    # correlated in time), so RANSAC's position prior is tighter than across drives; ICP closes
    # RANSAC's last few centimetres there (align.odometry_icp_m).
    ransac = dataclasses.replace(base.cfg.ransac, prior_sigma_m=cfg.odometry_prior_sigma_m)
    icp = base.cfg.icp
    if cfg.odometry_icp_m > 0:
        icp = dataclasses.replace(icp, enabled=True, max_correspondence_distance=cfg.odometry_icp_m)
    odometry_cfg = dataclasses.replace(base.cfg, ransac=ransac, icp=icp, registrar=odometry_views)
    odometry = Registrar(odometry_cfg, base.model, device, cached_scans=STREAM_CACHE)
    _Worker.registrars = {
        EDGE_KINDS.index("odometry"): odometry,
        EDGE_KINDS.index("cross_drive"): base,
        EDGE_KINDS.index("facing"): base,
    }
    _Worker.store = ScanStore(store)
    _Worker.check_cycle = cfg.check_cycle


def _register(rows: np.ndarray) -> list[Row]:
    """Rows of (source id, target id, kind code), all of one kind."""
    store = _Worker.store
    assert store is not None
    reg = _Worker.registrars[int(rows[0, 2])]
    # One object per scan of the chunk: each is read once, and the registrar's one batched
    # forward computes its features once however many of the chunk's pairs it is in (an
    # odometry chunk holds ~0.35 clouds per pair end).
    scans: dict[int, Scan] = {}

    def scan(i: int) -> Scan:
        if i not in scans:
            scans[i] = store.scan(i)
        return scans[i]

    pairs = []
    for s, t, _ in rows:
        src, tgt = scan(int(s)), scan(int(t))
        assert src.T_map_from_sensor_coarse is not None and tgt.T_map_from_sensor_coarse is not None
        prior = invert(tgt.T_map_from_sensor_coarse) @ src.T_map_from_sensor_coarse
        pairs.append(ScanPair(src, tgt, prior))
    out: list[Row] = []
    for r in reg.register_many(pairs, check_cycle=_Worker.check_cycle):
        if not r.ok:
            # counted by kind, not by value: "inliers 2 < registrar.min_inliers 3" -> "inliers <
            # registrar.min_inliers"
            reason = re.sub(r" [-+]?[\d.]+\b", "", r.reason.split(" (")[0])
            out.append((False, np.zeros(3), np.eye(3), 0, r.ambiguity, r.cycle_error_m, 0, reason))
            continue
        z = pose2(r.T_target_from_source)
        cov = right_covariance(registration_covariance(r, reg.cfg.voxel), z)
        out.append(
            (True, z, cov, r.num_inliers, r.ambiguity, r.cycle_error_m, r.views_disagreeing, "")
        )
    return out


def register_pairs(
    store: ScanStore,
    checkpoint: Path,
    rows: np.ndarray,
    kinds: np.ndarray,
    cfg: AlignConfig,
    device: str = "cpu",
    progress: bool = True,
    registration: dict[str, Any] | None = None,
) -> Measured:
    """Register ``rows`` (source, target scan ids of ``store``) of the edge ``kinds`` with the
    checkpoint's model (``registration``: overrides of its registration settings)."""
    rows = np.column_stack([rows, kinds]).astype(np.int64)
    chunks = [
        c
        for code in np.unique(kinds)
        for sel in [rows[kinds == code]]
        for c in (sel[k : k + cfg.batch_pairs] for k in range(0, len(sel), cfg.batch_pairs))
    ]
    workers = 1 if device != "cpu" else plan_workers(cfg.workers, len(chunks))
    # Worker processes one thread each (the parallelism is theirs); one process takes the cores.
    threads = 1 if workers > 1 else available_cores()
    args = (str(checkpoint), str(store.root), device, threads, cfg, registration)
    bar = tqdm(
        total=len(rows), desc="register", unit="pair", disable=not progress, dynamic_ncols=True
    )
    results: list[Row] = []
    if workers == 1:
        _start(*args)
        for c in chunks:
            results += _register(c)
            bar.update(len(c))
    else:
        with ProcessPoolExecutor(workers, initializer=_start, initargs=args) as pool:
            for c, res in zip(chunks, pool.map(_register, chunks), strict=True):
                results += res
                bar.update(len(c))
    bar.close()
    # Back in the order of ``rows`` (the chunks went kind by kind).
    order = np.concatenate([np.flatnonzero(kinds == code) for code in np.unique(kinds)])
    inv = np.empty_like(order)
    inv[order] = np.arange(len(order))
    results = [results[k] for k in inv]
    return Measured(
        np.array([r[0] for r in results], bool),
        np.array([r[1] for r in results]).reshape(-1, 3),
        np.array([r[2] for r in results]).reshape(-1, 3, 3),
        np.array([r[3] for r in results], np.int64),
        np.array([r[4] for r in results], float),
        np.array([r[5] for r in results], float),
        np.array([r[6] for r in results], np.int64),
        Counter(r[7] for r in results if not r[0]),
    )


# The checkpoint config's sections a registration depends on.
REGISTRAR_SECTIONS = ("voxel", "matching", "ransac", "icp", "registrar")


def registration_key(
    store: ScanStore,
    checkpoint: Path,
    mining: PairMiningConfig,
    cfg: AlignConfig,
    model_cfg: DiregConfig | None = None,
) -> str:
    """What the registrations depend on: the store's drives, the checkpoint file, the mining and
    the registration options (not the graph's, which can change without registering again),
    among them the registrar's as the checkpoint's config resolves them (a default that changed
    since it was written, e.g. ``registrar.source_frame``, registers again). ``model_cfg``: that
    config where the caller has loaded it (else it is read from the checkpoint)."""
    from direg_core.training.checkpoint import load_checkpoint

    c = model_cfg if model_cfg is not None else load_checkpoint(checkpoint).config
    registrar = {k: dataclasses.asdict(getattr(c, k)) for k in REGISTRAR_SECTIONS}
    st = checkpoint.stat()
    names = (
        "odometry_gaps",
        "odometry_prior_sigma_m",
        "odometry_icp_m",
        "check_cycle",
        "facing_ahead_m",
        "views",
        "odometry_views",
    )
    opts = {k: getattr(cfg, k) for k in names}
    key = [store.drive_key(), str(checkpoint.resolve()), st.st_size, st.st_mtime_ns]
    return json.dumps([key, dataclasses.asdict(mining), opts, registrar], sort_keys=True)


def save_registrations(
    path: Path, key: str, rows: np.ndarray, kinds: np.ndarray, m: Measured
) -> Path:
    """The registration stage's results, so that the graph can be solved again with other
    options without registering again (``direg align`` reuses them when ``key`` matches)."""
    np.savez(
        path,
        key=np.array(key),
        rows=rows,
        kinds=kinds,
        ok=m.ok,
        z=m.z,
        covariance=m.covariance,
        inliers=m.inliers,
        ambiguity=m.ambiguity,
        cycle_m=m.cycle_m,
        disagreeing=m.disagreeing,
        failures=np.array(json.dumps(dict(m.failures))),
    )
    return path


def load_registrations(path: Path, key: str) -> tuple[np.ndarray, np.ndarray, Measured] | None:
    """What ``save_registrations`` wrote, or None where there is none or it is for another key."""
    if not path.is_file():
        return None
    with np.load(path) as f:
        if str(f["key"]) != key or "disagreeing" not in f:  # older files lack the views' votes
            return None
        m = Measured(
            f["ok"],
            f["z"],
            f["covariance"],
            f["inliers"],
            f["ambiguity"],
            f["cycle_m"],
            f["disagreeing"],
            Counter(json.loads(str(f["failures"]))),
        )
        return f["rows"], f["kinds"], m


def gate(
    rows: np.ndarray, kinds: np.ndarray, gnss: np.ndarray, m: Measured, cfg: AlignConfig
) -> tuple[np.ndarray, Counter[str]]:
    """Which registered pairs become edges, and why the others do not (counted). ``rows`` are
    (source, target) rows of ``gnss`` (n, 3)."""
    keep = m.ok.copy()
    why: Counter[str] = Counter(m.failures)
    odo = kinds == EDGE_KINDS.index("odometry")
    cross = np.isin(kinds, [EDGE_KINDS.index("cross_drive"), EDGE_KINDS.index("facing")])
    motion = between(gnss[rows[:, 1]], gnss[rows[:, 0]])
    gap = np.maximum(1, np.abs(rows[:, 0] - rows[:, 1]))  # rows of one drive are consecutive
    tests = [
        (
            "odometry departs from the GNSS motion",
            odo,
            np.linalg.norm(m.z[:, :2] - motion[:, :2], axis=1) > cfg.odometry_gate_m * np.sqrt(gap),
        ),
        (
            "odometry turns away from the GNSS heading change",
            odo,
            np.degrees(np.abs(wrap(m.z[:, 2] - motion[:, 2])))
            > cfg.odometry_gate_deg * np.sqrt(gap),
        ),
        ("cross-drive ambiguity >= align.max_ambiguity", cross, m.ambiguity >= cfg.max_ambiguity),
        (
            "cross-drive cycle error >= align.max_cycle_error_m",
            cross,
            cfg.check_cycle & ~(m.cycle_m < cfg.max_cycle_error_m),
        ),
        (
            "cross-drive views disagree > align.max_disagreeing_views",
            cross,
            m.disagreeing > cfg.max_disagreeing_views,
        ),
    ]
    for reason, kind, bad in tests:
        drop = keep & kind & bad
        if drop.any():
            why[reason] += int(drop.sum())
        keep &= ~drop
    return keep, why


def edge_information(cov: np.ndarray, cfg: AlignConfig) -> np.ndarray:
    """(m, 3, 3) information of registration edges: the inlier covariance plus the model's."""
    model = np.diag(
        [cfg.model_sigma_m**2, cfg.model_sigma_m**2, np.radians(cfg.model_sigma_deg) ** 2]
    )
    return np.linalg.inv(cov + model)


__all__ = ["EDGE_KINDS", "Measured", "edge_information", "edge_pairs", "gate", "register_pairs"]
