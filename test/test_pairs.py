"""Pair mining: radius / heading / cap respected, conventions exact, splits disjoint by place."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest

from direg_core.cloud import Scan
from direg_core.config import PairMiningConfig
from direg_core.errors import ConfigError
from direg_core.io.pairs import (
    SPLITS,
    assign_tile_splits,
    format_pair_statistics,
    make_pair,
    mine_cross_drive_pairs,
    mine_pairs,
    mine_within_drive_pairs,
    pair_statistics,
    scan_splits,
    tile_of,
)
from direg_core.transforms import apply, invert, se2, yaw_of

WORLD = np.random.default_rng(7).uniform(-30, 1030, (400, 2))
OFFSETS = {f"d{k}": np.array([1.5 * k, -0.7 * k]) for k in range(4)}  # per-drive GNSS bias


def drives(n_drives: int = 4, n: int = 120, step: float = 8.0) -> list[Scan]:
    """Drives along a wavy road, some driven backwards, GNSS = GT shifted by a per-drive bias."""
    scans = []
    for d in range(n_drives):
        name = f"d{d}"
        backwards = d % 2 == 1
        for i in range(n):
            x = (n - 1 - i if backwards else i) * step + d * 0.9
            y = 3.0 * np.sin(x / 40.0) + (3.5 if backwards else 0.0)
            yaw = np.arctan(3.0 / 40.0 * np.cos(x / 40.0)) + (np.pi if backwards else 0.0)
            T_gt = se2(x, y, yaw)
            T_coarse = se2(*OFFSETS[name], 0.0) @ T_gt
            pts = apply(invert(T_gt), np.c_[WORLD, np.zeros(len(WORLD))])  # world -> sensor
            scans.append(
                Scan(
                    points=pts,
                    stamp_ns=i * 10**8,
                    drive=name,
                    index=i,
                    T_map_from_sensor_coarse=T_coarse,
                    T_map_from_sensor_gt=T_gt,
                )
            )
    return scans


CFG = PairMiningConfig(
    cross_drive_radius=15.0,
    max_heading_diff_deg=60.0,
    within_drive_gaps=[1, 3],
    max_pairs_per_scan=2,
    tile_size=100.0,
    split_fractions=[0.6, 0.2, 0.2],
    seed=0,
)


def test_conventions_exact() -> None:
    scans = drives(2, 5)
    pair = make_pair(scans[7], scans[1])
    world = apply(scans[7].T_map_from_sensor_gt, scans[7].points)
    np.testing.assert_allclose(
        apply(pair.T_gt, scans[7].points),
        apply(invert(scans[1].T_map_from_sensor_gt), world),
        atol=1e-9,
    )
    T_prior = invert(scans[1].T_map_from_sensor_coarse) @ scans[7].T_map_from_sensor_coarse
    np.testing.assert_array_equal(pair.T_prior, T_prior)
    no_coarse = replace(scans[7], T_map_from_sensor_coarse=None, T_map_from_sensor_gt=None)
    p2 = make_pair(no_coarse, scans[1])
    np.testing.assert_array_equal(p2.T_prior, np.eye(4))
    assert p2.T_gt is None and pair.name == "d1:2->d0:1"


def _valid_cross(a: Scan, b: Scan, cfg: PairMiningConfig) -> bool:
    ca, cb = a.T_map_from_sensor_coarse, b.T_map_from_sensor_coarse
    dyaw = abs(np.degrees(np.angle(np.exp(1j * (yaw_of(ca) - yaw_of(cb))))))
    return (
        a.drive != b.drive
        and np.linalg.norm(ca[:2, 3] - cb[:2, 3]) <= cfg.cross_drive_radius
        and dyaw <= cfg.max_heading_diff_deg
    )


def test_cross_drive_radius_heading_cap_and_completeness() -> None:
    scans = drives()
    pairs = mine_cross_drive_pairs(scans, CFG)
    assert pairs
    for p in pairs:
        assert _valid_cross(p.source, p.target, CFG)
    per_source: dict[str, int] = {}
    for p in pairs:
        key = f"{p.source.drive}:{p.source.index}"
        per_source[key] = per_source.get(key, 0) + 1
    assert max(per_source.values()) <= CFG.max_pairs_per_scan
    # opposite directions (d0 vs d1) are never paired at 60 degrees
    assert not any({p.source.drive, p.target.drive} == {"d0", "d1"} for p in pairs)
    # with no cap, exactly the brute-force set of valid unordered pairs comes out, once each
    big = replace(CFG, max_pairs_per_scan=10_000, candidates_per_scan=10_000)
    got = [frozenset((id(p.source), id(p.target))) for p in mine_cross_drive_pairs(scans, big)]
    want = {
        frozenset((id(a), id(b)))
        for a, b in itertools.combinations(scans, 2)
        if _valid_cross(a, b, big)
    }
    assert len(got) == len(set(got)) and set(got) == want


def test_deterministic_with_seed() -> None:
    scans = drives()
    names = [p.name for p in mine_cross_drive_pairs(scans, CFG)]
    assert names == [p.name for p in mine_cross_drive_pairs(scans, CFG)]
    assert names != [p.name for p in mine_cross_drive_pairs(scans, replace(CFG, seed=1))]


def test_within_drive_gaps() -> None:
    scans = drives(2, 10)
    pairs = mine_within_drive_pairs(scans, CFG)
    assert len(pairs) == 2 * ((10 - 1) + (10 - 3))
    for p in pairs:
        assert p.source.drive == p.target.drive and p.source.index - p.target.index in (1, 3)
        np.testing.assert_allclose(p.T_prior, p.T_gt, atol=1e-9)  # same drive, same GNSS bias


def test_split_is_disjoint_by_place() -> None:
    scans = drives()
    tiles = assign_tile_splits(scans, CFG)
    assert set(tiles.values()) == set(SPLITS)
    split_of = scan_splits(scans, CFG)
    out = mine_pairs(scans, CFG)
    assert all(out[s] for s in SPLITS)
    tile_split: dict[tuple[int, int], str] = {}
    for name, pairs in out.items():
        for p in pairs:
            for s in (p.source, p.target):
                t = tile_of(s.T_map_from_sensor_coarse[:2, 3], CFG.tile_size)
                assert tile_split.setdefault(t, name) == name, f"tile {t} in two splits"
                assert tiles[t] == name
    # every scan's split follows its tile; the fractions hold roughly (by scan count)
    frac = {s: split_of.count(s) / len(scans) for s in SPLITS}
    assert abs(frac["train"] - 0.6) < 0.2
    total = sum(len(v) for v in out.values())
    mined_all = mine_cross_drive_pairs(scans, CFG) + mine_within_drive_pairs(scans, CFG)
    assert 0 < total <= len(mined_all) + len(scans) * CFG.max_pairs_per_scan


def test_statistics_know_the_gnss_bias() -> None:
    scans = drives()
    out = mine_pairs(scans, replace(CFG, within_drive_gaps=[]))
    stats = pair_statistics(out, overlap_radius=0.5)
    for name, pairs in out.items():
        want = [np.linalg.norm(OFFSETS[p.source.drive] - OFFSETS[p.target.drive]) for p in pairs]
        assert stats[name].n_pairs == len(pairs) == stats[name].n_with_gt
        assert stats[name].prior_translation_error_mean == pytest.approx(np.mean(want), abs=1e-9)
        assert stats[name].prior_rotation_error_deg_p90 == pytest.approx(0.0, abs=1e-5)
        assert stats[name].distance_mean <= CFG.cross_drive_radius + 5.0
        assert stats[name].overlap_mean == pytest.approx(1.0)  # same static world, GT applied
    text = format_pair_statistics(stats)
    assert text.splitlines()[0].startswith("split") and len(text.splitlines()) == 4


def test_config_errors_name_the_key() -> None:
    with pytest.raises(ConfigError, match="data.mining.split_fractions"):
        mine_pairs(drives(1, 2), replace(CFG, split_fractions=[1.0, 0.0]))
    with pytest.raises(ConfigError, match="data.mining.tile_size"):
        mine_pairs(drives(1, 2), replace(CFG, tile_size=0.0))
