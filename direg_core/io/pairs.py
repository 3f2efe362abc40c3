"""Training / evaluation pairs mined from drives by their coarse poses, split by place.

Across drives: two scans of different drives whose coarse (GNSS) sensor positions lie within
``cross_drive_radius`` and whose headings differ by at most ``max_heading_diff_deg`` — the
crowdsourced setting, where the only hint that two cars saw the same place is consumer GNSS.
Within a drive: scan ``i + gap`` (source) against scan ``i`` (target) for every gap in
``within_drive_gaps``.

Every pair gets ``T_prior = inv(T_map_from_tgt_coarse) @ T_map_from_src_coarse`` (the GNSS guess of
``T_target_from_source``; identity without coarse poses) and ``T_gt`` from the GT poses where both
scans have one. Places are split into train / val / test by square tiles of ``tile_size`` metres;
a pair is kept only when both scans lie in tiles of the same split, so no place is seen in two
splits.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from scipy.spatial import cKDTree

from direg_core.cloud import Scan, ScanPair
from direg_core.config import PairMiningConfig
from direg_core.errors import ConfigError
from direg_core.transforms import apply, invert, rotation_error_deg, translation_error, yaw_of

SPLITS = ("train", "val", "test")
Tile = tuple[int, int]


def _check(cfg: PairMiningConfig) -> None:
    where = "data.mining"
    if cfg.cross_drive_radius < 0:
        raise ConfigError(f"{where}.cross_drive_radius must be >= 0, got {cfg.cross_drive_radius}")
    if not 0 <= cfg.max_heading_diff_deg <= 180:
        raise ConfigError(
            f"{where}.max_heading_diff_deg must lie in [0, 180], got {cfg.max_heading_diff_deg}"
        )
    if cfg.max_pairs_per_scan < 0:
        raise ConfigError(f"{where}.max_pairs_per_scan must be >= 0, got {cfg.max_pairs_per_scan}")
    if any(g < 1 for g in cfg.within_drive_gaps):
        raise ConfigError(f"{where}.within_drive_gaps must be >= 1, got {cfg.within_drive_gaps}")
    if cfg.tile_size <= 0:
        raise ConfigError(f"{where}.tile_size must be > 0, got {cfg.tile_size}")
    f = cfg.split_fractions
    if len(f) != len(SPLITS) or any(x < 0 for x in f) or sum(f) <= 0:
        raise ConfigError(
            f"{where}.split_fractions needs {len(SPLITS)} non-negative numbers "
            f"({', '.join(SPLITS)}) with a positive sum, got {f}"
        )


# ---------------------------------------------------------------------------------------------
# Pairs
# ---------------------------------------------------------------------------------------------
def make_pair(source: Scan, target: Scan) -> ScanPair:
    """A pair with ``T_prior`` from the coarse poses (identity without) and ``T_gt`` from GT."""
    cs, ct = source.T_map_from_sensor_coarse, target.T_map_from_sensor_coarse
    gs, gt = source.T_map_from_sensor_gt, target.T_map_from_sensor_gt
    T_prior = invert(ct) @ cs if cs is not None and ct is not None else np.eye(4)
    T_gt = invert(gt) @ gs if gs is not None and gt is not None else None
    return ScanPair(
        source=source,
        target=target,
        T_prior=T_prior,
        T_gt=T_gt,
        name=f"{source.drive}:{source.index}->{target.drive}:{target.index}",
    )


def scan_position(scan: Scan) -> np.ndarray | None:
    """Where a scan was taken, for splitting: its coarse position, else GT, else None."""
    T = scan.T_map_from_sensor_coarse
    T = scan.T_map_from_sensor_gt if T is None else T
    return None if T is None else T[:2, 3]


def mine_cross_drive_pairs(
    scans: Sequence[Scan], cfg: PairMiningConfig, splits: Sequence[str | None] | None = None
) -> list[ScanPair]:
    """Pairs of scans from different drives that GNSS says are close and similarly headed.

    Each scan is the source of at most ``cfg.max_pairs_per_scan`` pairs, drawn (seeded) among its
    candidates; an unordered pair is mined once. With ``splits`` (one per scan), candidates must
    share the source's split.
    """
    _check(cfg)
    idx = [i for i, s in enumerate(scans) if s.T_map_from_sensor_coarse is not None]
    if len(idx) < 2 or cfg.max_pairs_per_scan == 0:
        return []
    coarse = [cast(np.ndarray, scans[i].T_map_from_sensor_coarse) for i in idx]  # not None: idx
    xy = np.array([T[:2, 3] for T in coarse])
    yaw = np.array([yaw_of(T) for T in coarse])
    drive = [scans[i].drive for i in idx]
    neighbours = cKDTree(xy).query_ball_point(xy, r=cfg.cross_drive_radius)
    max_dyaw = np.radians(cfg.max_heading_diff_deg)
    rng = np.random.default_rng(cfg.seed)
    taken: set[tuple[int, int]] = set()
    pairs: list[ScanPair] = []
    for a, cand in enumerate(neighbours):
        dyaw = np.abs(np.angle(np.exp(1j * (yaw[cand] - yaw[a])))) if cand else np.zeros(0)
        ok = [
            b
            for b, d in zip(cand, dyaw)
            if drive[b] != drive[a]
            and d <= max_dyaw + 1e-12
            and (min(a, b), max(a, b)) not in taken
            and (
                splits is None or (splits[idx[a]] is not None and splits[idx[a]] == splits[idx[b]])
            )
        ]
        if not ok:
            continue
        ok.sort()  # query_ball_point's order is not part of its contract; the draw must be
        chosen = rng.choice(len(ok), size=min(cfg.max_pairs_per_scan, len(ok)), replace=False)
        for c in sorted(chosen.tolist()):
            b = ok[c]
            taken.add((min(a, b), max(a, b)))
            pairs.append(make_pair(scans[idx[a]], scans[idx[b]]))
    return pairs


def mine_within_drive_pairs(
    scans: Sequence[Scan], cfg: PairMiningConfig, splits: Sequence[str | None] | None = None
) -> list[ScanPair]:
    """Scan ``i + gap`` (source) against scan ``i`` (target) of the same drive, per gap."""
    _check(cfg)
    by_drive: dict[str, list[int]] = {}
    for i, scan in enumerate(scans):
        by_drive.setdefault(scan.drive, []).append(i)
    pairs: list[ScanPair] = []
    for members in by_drive.values():
        members.sort(key=lambda i: (scans[i].stamp_ns, scans[i].index))
        for gap in cfg.within_drive_gaps:
            for k in range(len(members) - gap):
                t, s = members[k], members[k + gap]
                if splits is None or (splits[s] is not None and splits[s] == splits[t]):
                    pairs.append(make_pair(scans[s], scans[t]))
    return pairs


# ---------------------------------------------------------------------------------------------
# Geographic split
# ---------------------------------------------------------------------------------------------
def tile_of(xy: np.ndarray, tile_size: float) -> Tile:
    """Integer index of the square tile holding the 2-D position ``xy``."""
    return int(np.floor(xy[0] / tile_size)), int(np.floor(xy[1] / tile_size))


def assign_tile_splits(scans: Sequence[Scan], cfg: PairMiningConfig) -> dict[Tile, str]:
    """Tile -> split: tiles in a seeded random order take splits by cumulative scan count.

    Weighting by scans (not tiles) makes ``split_fractions`` hold for the data rather than for
    empty countryside; a tile goes to the split in whose share the middle of its scans falls.
    """
    _check(cfg)
    counts: dict[Tile, int] = {}
    for s in scans:
        p = scan_position(s)
        if p is not None:
            t = tile_of(p, cfg.tile_size)
            counts[t] = counts.get(t, 0) + 1
    tiles = sorted(counts)
    if not tiles:
        return {}
    order = np.random.default_rng(cfg.seed).permutation(len(tiles))
    bounds = np.cumsum(cfg.split_fractions) / sum(cfg.split_fractions)
    total = sum(counts.values())
    out: dict[Tile, str] = {}
    seen = 0
    for k in order:
        tile = tiles[k]
        middle = (seen + counts[tile] / 2) / total
        split = int(np.searchsorted(bounds, middle, side="right"))
        out[tile] = SPLITS[min(split, len(SPLITS) - 1)]
        seen += counts[tile]
    return out


def scan_splits(scans: Sequence[Scan], cfg: PairMiningConfig) -> list[str | None]:
    """The split of every scan's tile (None for a scan with no pose to place it by)."""
    tiles = assign_tile_splits(scans, cfg)
    out: list[str | None] = []
    for s in scans:
        p = scan_position(s)
        out.append(None if p is None else tiles[tile_of(p, cfg.tile_size)])
    return out


def mine_pairs(scans: Sequence[Scan], cfg: PairMiningConfig) -> dict[str, list[ScanPair]]:
    """Cross-drive and within-drive pairs, by split:
    ``{'train': [...], 'val': [...], 'test': [...]}``.

    Splits are fixed per scan first, so a scan near a tile border keeps its pair quota among the
    scans of its own split instead of losing pairs that would be dropped afterwards.
    """
    splits = scan_splits(scans, cfg)
    index = {id(s): k for k, s in enumerate(scans)}
    out: dict[str, list[ScanPair]] = {name: [] for name in SPLITS}
    for p in mine_cross_drive_pairs(scans, cfg, splits) + mine_within_drive_pairs(
        scans, cfg, splits
    ):
        split = splits[index[id(p.source)]]
        assert split is not None and split == splits[index[id(p.target)]]
        out[split].append(p)
    return out


# ---------------------------------------------------------------------------------------------
# Statistics
# ---------------------------------------------------------------------------------------------
@dataclass
class PairStats:
    """Summary of one split's pairs. Errors are of the GNSS prior against GT (pairs with GT)."""

    n_pairs: int
    n_with_gt: int
    n_drives: int
    distance_mean: float
    distance_median: float
    prior_translation_error_mean: float
    prior_translation_error_median: float
    prior_translation_error_p90: float
    prior_rotation_error_deg_mean: float
    prior_rotation_error_deg_median: float
    prior_rotation_error_deg_p90: float
    overlap_mean: float | None = None


def overlap_ratio(pair: ScanPair, radius: float, dim: int = 2) -> float:
    """Fraction of source points within ``radius`` of a target point under T_gt (else T_prior)."""
    T = pair.T_gt if pair.T_gt is not None else pair.T_prior
    src = apply(T, pair.source.points[:, :dim])
    if len(src) == 0 or len(pair.target) == 0:
        return 0.0
    d, _ = cKDTree(pair.target.points[:, :dim]).query(src, k=1, distance_upper_bound=radius)
    return float(np.mean(np.isfinite(d)))


def pair_statistics(
    splits: dict[str, list[ScanPair]], overlap_radius: float | None = None, dim: int = 2
) -> dict[str, PairStats]:
    """Per split: pair count, distance between the two scans (GT, else prior), GNSS prior error vs
    GT (translation m, rotation deg), and optionally the mean overlap ratio at
    ``overlap_radius``."""
    nan = float("nan")
    out: dict[str, PairStats] = {}
    for name, pairs in splits.items():
        dist = np.array(
            [np.linalg.norm((p.T_gt if p.T_gt is not None else p.T_prior)[:3, 3]) for p in pairs]
        )
        with_gt = [(p.T_prior, p.T_gt) for p in pairs if p.T_gt is not None]
        te = np.array([translation_error(T_prior, T_gt) for T_prior, T_gt in with_gt])
        re = np.array([rotation_error_deg(T_prior, T_gt) for T_prior, T_gt in with_gt])

        def stat(a: np.ndarray, f: str) -> float:
            if len(a) == 0:
                return nan
            average: dict[str, Callable[[np.ndarray], Any]] = {"mean": np.mean, "median": np.median}
            return float(average[f](a)) if f != "p90" else float(np.percentile(a, 90))

        overlap = None
        if overlap_radius is not None and pairs:
            overlap = float(np.mean([overlap_ratio(p, overlap_radius, dim) for p in pairs]))
        drives = {p.source.drive for p in pairs} | {p.target.drive for p in pairs}
        out[name] = PairStats(
            n_pairs=len(pairs),
            n_with_gt=len(with_gt),
            n_drives=len(drives),
            distance_mean=stat(dist, "mean"),
            distance_median=stat(dist, "median"),
            prior_translation_error_mean=stat(te, "mean"),
            prior_translation_error_median=stat(te, "median"),
            prior_translation_error_p90=stat(te, "p90"),
            prior_rotation_error_deg_mean=stat(re, "mean"),
            prior_rotation_error_deg_median=stat(re, "median"),
            prior_rotation_error_deg_p90=stat(re, "p90"),
            overlap_mean=overlap,
        )
    return out


def format_pair_statistics(stats: dict[str, PairStats]) -> str:
    """A small fixed-width table of ``pair_statistics`` for logs and ``direg simulate``."""
    head = (
        f"{'split':<6} {'pairs':>6} {'w/ GT':>6} {'drives':>6} {'dist mean/med (m)':>18} "
        f"{'prior err t mean/med/p90 (m)':>29} {'prior err R mean/med/p90 (deg)':>31} "
        f"{'overlap':>8}"
    )
    lines = [head]
    for name, s in stats.items():
        ov = "-" if s.overlap_mean is None else f"{s.overlap_mean:.2f}"
        lines.append(
            f"{name:<6} {s.n_pairs:>6} {s.n_with_gt:>6} {s.n_drives:>6} "
            f"{s.distance_mean:>9.2f}/{s.distance_median:<8.2f} "
            f"{s.prior_translation_error_mean:>11.2f}/{s.prior_translation_error_median:.2f}/"
            f"{s.prior_translation_error_p90:<7.2f} "
            f"{s.prior_rotation_error_deg_mean:>12.2f}/{s.prior_rotation_error_deg_median:.2f}/"
            f"{s.prior_rotation_error_deg_p90:<7.2f} {ov:>8}"
        )
    return "\n".join(lines)
