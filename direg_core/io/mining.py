"""Pair mining on arrays: the rules of ``pairs.py`` in O(n log n), for memory and for a store alike.

A ``ScanTable`` is what mining needs of each scan: its drive, its position in the drive, stamp,
coarse position and heading, and the place it is split by. Every rule is a vectorised pass:

- split: square tiles of ``tile_size`` take splits in a seeded order by cumulative scan count;
- cross-drive: each scan looks at its ``candidates_per_scan`` nearest scans within
  ``cross_drive_radius`` (one k-d tree query, chunked) and keeps the valid ones (another drive,
  heading within ``max_heading_diff_deg``, same split); among those it draws at most
  ``max_pairs_per_scan`` by a seeded hash of the two scans' (drive, index), so the draw depends
  neither on the order scans come in nor on how the work is chunked; an unordered pair drawn by
  both of its scans is kept once;
- within-drive: scan ``i + gap`` against scan ``i`` for every gap, both in one split.

Pairs come out as (source, target) rows of table indices, sorted by the scans' (drive, index), so
the same scans give the same pairs whether they sit in memory or in a store.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from direg_core.config import PairMiningConfig
from direg_core.errors import ConfigError

SPLITS = ("train", "val", "test")
CHUNK = 4096  # scans per k-d tree query: bounds the (chunk, k) candidate arrays to ~2 MB each
_NONE = -1  # split code of a scan with no place


@dataclass
class ScanTable:
    """Per scan (n rows): ``drive`` codes into ``drive_names``, ``index`` in the drive,
    ``stamp`` ns, coarse ``xy`` / ``yaw`` (NaN without a coarse pose) and the ``place`` it is
    split by (coarse, else GT position; NaN without either)."""

    drive_names: list[str]
    drive: np.ndarray
    index: np.ndarray
    stamp: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    place: np.ndarray

    def __len__(self) -> int:
        return len(self.drive)

    @property
    def has_coarse(self) -> np.ndarray:
        return np.isfinite(self.xy[:, 0])

    def uid(self) -> np.ndarray:
        """A key ordering scans by (drive name, index), whatever order the table holds them."""
        rank = np.argsort(np.argsort(np.asarray(self.drive_names, dtype=object)))
        return (rank[self.drive].astype(np.int64) << 32) | self.index.astype(np.int64)

    @staticmethod
    def concat(tables: Sequence[ScanTable]) -> ScanTable:
        names: list[str] = []
        drives = []
        for t in tables:
            drives.append(t.drive + len(names))
            names.extend(t.drive_names)
        cat = np.concatenate
        return ScanTable(
            names,
            cat(drives) if drives else np.zeros(0, np.int64),
            cat([t.index for t in tables]) if tables else np.zeros(0, np.int64),
            cat([t.stamp for t in tables]) if tables else np.zeros(0, np.int64),
            cat([t.xy for t in tables]) if tables else np.zeros((0, 2)),
            cat([t.yaw for t in tables]) if tables else np.zeros(0),
            cat([t.place for t in tables]) if tables else np.zeros((0, 2)),
        )


def table_from_poses(
    drive_name: str, stamps: np.ndarray, coarse: np.ndarray, gt: np.ndarray
) -> ScanTable:
    """The table of one drive from its (n,) stamps and (n, 4, 4) poses (NaN where absent)."""
    n = len(stamps)
    xy = coarse[:, :2, 3].astype(np.float64)
    yaw = np.arctan2(coarse[:, 1, 0], coarse[:, 0, 0])
    place = np.where(np.isfinite(xy[:, :1]), xy, gt[:, :2, 3])
    return ScanTable(
        [drive_name],
        np.zeros(n, np.int64),
        np.arange(n, dtype=np.int64),
        np.asarray(stamps, np.int64),
        xy,
        yaw,
        place,
    )


def check_mining(cfg: PairMiningConfig) -> None:
    where = "data.mining"
    if cfg.cross_drive_radius < 0:
        raise ConfigError(f"{where}.cross_drive_radius must be >= 0, got {cfg.cross_drive_radius}")
    if not 0 <= cfg.max_heading_diff_deg <= 180:
        raise ConfigError(
            f"{where}.max_heading_diff_deg must lie in [0, 180], got {cfg.max_heading_diff_deg}"
        )
    if cfg.max_pairs_per_scan < 0:
        raise ConfigError(f"{where}.max_pairs_per_scan must be >= 0, got {cfg.max_pairs_per_scan}")
    if cfg.candidates_per_scan < 1:
        raise ConfigError(
            f"{where}.candidates_per_scan must be >= 1, got {cfg.candidates_per_scan}"
        )
    if any(g < 1 for g in cfg.within_drive_gaps):
        raise ConfigError(f"{where}.within_drive_gaps must be >= 1, got {cfg.within_drive_gaps}")
    if cfg.facing_ahead_m < 0:
        raise ConfigError(f"{where}.facing_ahead_m must be >= 0, got {cfg.facing_ahead_m}")
    if cfg.tile_size <= 0:
        raise ConfigError(f"{where}.tile_size must be > 0, got {cfg.tile_size}")
    f = cfg.split_fractions
    if len(f) != len(SPLITS) or any(x < 0 for x in f) or sum(f) <= 0:
        raise ConfigError(
            f"{where}.split_fractions needs {len(SPLITS)} non-negative numbers "
            f"({', '.join(SPLITS)}) with a positive sum, got {f}"
        )


# ---------------------------------------------------------------------------------------------
# Splits
# ---------------------------------------------------------------------------------------------
def tile_splits(
    place: np.ndarray, cfg: PairMiningConfig
) -> tuple[np.ndarray, dict[tuple[int, int], str]]:
    """Per scan its split code (index into ``SPLITS``, -1 without a place), and tile -> split.

    Tiles in a seeded random order take splits by cumulative scan count: weighting by scans (not
    tiles) makes ``split_fractions`` hold for the data rather than for empty countryside; a tile
    goes to the split in whose share the middle of its scans falls.
    """
    check_mining(cfg)
    code = np.full(len(place), _NONE, np.int64)
    placed = np.flatnonzero(np.isfinite(place[:, 0]))
    if len(placed) == 0:
        return code, {}
    tiles_of = np.floor(place[placed] / cfg.tile_size).astype(np.int64)
    tiles, inverse, counts = np.unique(tiles_of, axis=0, return_inverse=True, return_counts=True)
    order = np.random.default_rng(cfg.seed).permutation(len(tiles))
    bounds = np.cumsum(cfg.split_fractions) / sum(cfg.split_fractions)
    seen = np.cumsum(counts[order]) - counts[order]
    middle = (seen + counts[order] / 2) / counts.sum()
    split_of_tile = np.empty(len(tiles), np.int64)
    split_of_tile[order] = np.minimum(
        np.searchsorted(bounds, middle, side="right"), len(SPLITS) - 1
    )
    code[placed] = split_of_tile[inverse.reshape(-1)]
    return code, {(int(a), int(b)): SPLITS[s] for (a, b), s in zip(tiles, split_of_tile)}


# ---------------------------------------------------------------------------------------------
# Pairs
# ---------------------------------------------------------------------------------------------
def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser: a well-spread uint64 hash of uint64 keys."""
    x = x.astype(np.uint64)
    with np.errstate(over="ignore"):
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def _scan_hash(t: ScanTable, seed: int) -> np.ndarray:
    names = np.array([zlib.crc32(n.encode()) for n in t.drive_names], np.uint64)
    with np.errstate(over="ignore"):
        key = (names[t.drive] << np.uint64(32)) ^ t.index.astype(np.uint64)
        return _mix(key ^ _mix(np.full(len(t), seed, np.uint64)))


def _unique_rows(pairs: np.ndarray, uid: np.ndarray) -> np.ndarray:
    """Rows sorted by the scans' (drive, index); an unordered pair kept once (the first)."""
    if len(pairs) == 0:
        return pairs.reshape(0, 2)
    order = np.lexsort((uid[pairs[:, 1]], uid[pairs[:, 0]]))
    pairs = pairs[order]
    lo = np.minimum(uid[pairs[:, 0]], uid[pairs[:, 1]])
    hi = np.maximum(uid[pairs[:, 0]], uid[pairs[:, 1]])
    _, first = np.unique(np.stack([lo, hi], 1), axis=0, return_index=True)
    return pairs[np.sort(first)]


def cross_drive_ids(
    t: ScanTable,
    cfg: PairMiningConfig,
    split: np.ndarray | None,
    ahead_m: float = 0.0,
    facing: bool = False,
) -> np.ndarray:
    """(P, 2) source/target rows of scans of different drives that GNSS puts close together.

    With ``facing``, the partners of a scan face it instead (heading within
    ``max_heading_diff_deg`` of its reverse) and lie ``ahead_m`` in front of it (within the
    radius): scans of drives in opposite directions whose forward sensors see the same stretch.
    """
    check_mining(cfg)
    ok = t.has_coarse if split is None else t.has_coarse & (split != _NONE)
    idx = np.flatnonzero(ok)
    K = cfg.max_pairs_per_scan
    if len(idx) < 2 or K == 0:
        return np.zeros((0, 2), np.int64)
    tree = cKDTree(t.xy[idx])
    k = min(cfg.candidates_per_scan + 1, len(idx))  # + 1: a scan finds itself first
    h = _scan_hash(t, cfg.seed)
    max_dyaw = np.radians(cfg.max_heading_diff_deg) + 1e-12
    out = []
    for start in range(0, len(idx), CHUNK):
        a = idx[start : start + CHUNK]
        at = t.xy[a] + ahead_m * np.c_[np.cos(t.yaw[a]), np.sin(t.yaw[a])]
        _, nb = tree.query(at, k=k, distance_upper_bound=cfg.cross_drive_radius)
        nb = nb.reshape(len(a), k)
        valid = nb < len(idx)
        b = idx[np.where(valid, nb, 0)]
        A = a[:, None]
        valid &= t.drive[b] != t.drive[A]
        turn = np.pi if facing else 0.0
        valid &= np.abs(np.angle(np.exp(1j * (t.yaw[b] - t.yaw[A] - turn)))) <= max_dyaw
        if split is not None:
            valid &= split[b] == split[A]
        key = _mix(h[A] ^ _mix(h[b]))  # ordered: a's draw is its own
        key = np.where(valid, key, np.iinfo(np.uint64).max)
        pick = np.argsort(key, axis=1, kind="stable")[:, :K]
        chosen_b = np.take_along_axis(b, pick, 1)
        chosen = np.take_along_axis(valid, pick, 1)
        out.append(np.stack([np.broadcast_to(A, chosen_b.shape)[chosen], chosen_b[chosen]], 1))
    return _unique_rows(np.concatenate(out), t.uid())


def within_drive_ids(t: ScanTable, cfg: PairMiningConfig, split: np.ndarray | None) -> np.ndarray:
    """(P, 2) rows: scan ``i + gap`` (source) against scan ``i`` (target) of one drive, per gap."""
    check_mining(cfg)
    if not cfg.within_drive_gaps or len(t) == 0:
        return np.zeros((0, 2), np.int64)
    order = np.lexsort((t.index, t.stamp, t.drive))  # per drive, by time
    d = t.drive[order]
    out = []
    for gap in cfg.within_drive_gaps:
        if gap >= len(order):
            continue
        tgt, src = order[:-gap], order[gap:]
        keep = d[:-gap] == d[gap:]
        if split is not None:
            keep &= (split[src] != _NONE) & (split[src] == split[tgt])
        out.append(np.stack([src[keep], tgt[keep]], 1))
    if not out:
        return np.zeros((0, 2), np.int64)
    pairs = np.concatenate(out)
    uid = t.uid()
    return pairs[np.lexsort((uid[pairs[:, 1]], uid[pairs[:, 0]]))]


def mine_ids(t: ScanTable, cfg: PairMiningConfig) -> dict[str, np.ndarray]:
    """Cross-drive, within-drive, then facing (``facing_ahead_m``) (source, target) rows per split.

    Splits are fixed per scan first, so a scan near a tile border keeps its pair quota among the
    scans of its own split instead of losing pairs that would be dropped afterwards.
    """
    split, _ = tile_splits(t.place, cfg)
    found = [cross_drive_ids(t, cfg, split), within_drive_ids(t, cfg, split)]
    if cfg.facing_ahead_m > 0:
        found.append(cross_drive_ids(t, cfg, split, cfg.facing_ahead_m, facing=True))
    pairs = np.concatenate(found)
    of = split[pairs[:, 0]] if len(pairs) else np.zeros(0, np.int64)
    return {name: pairs[of == k] for k, name in enumerate(SPLITS)}
