"""Real-data loaders (skipped where ../shared/data is absent) and the gt.log round trip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from direg_core.cloud import ScanPair
from direg_core.io.datasets.hires2019 import (
    astyx_synthetic_pairs,
    load_astyx_frames,
    load_astyx_txt,
)
from direg_core.io.datasets.oxford import (
    PAIRS_GT,
    load_oxford_scans,
    oxford_pairs,
    read_consecutive_gt,
    sparsify_scan,
)
from direg_core.io.datasets.threedmatch import (
    GtLogEntry,
    gt_log_dict,
    load_demo_pairs,
    read_gt_log,
    write_gt_log,
)
from direg_core.transforms import apply, se2


def inlier_fraction(pair: ScanPair, T: np.ndarray, radius: float, dim: int) -> float:
    d, _ = cKDTree(pair.target.points[:, :dim]).query(apply(T, pair.source.points[:, :dim]), k=1)
    return float(np.mean(d < radius))


def test_oxford_scans_and_composed_gt(shared_data: Path) -> None:
    root = shared_data / "oxford_radar_robotcar_tiny"
    scans = load_oxford_scans(root)
    assert len(scans) == 11 and scans[0].feature_names == ("rcs",)
    assert 60 <= scans[0].features.min() and scans[0].features.max() <= 255
    assert np.all(scans[0].points[:, 2] == 0) and 4000 < len(scans[0]) < 6000
    rows = read_consecutive_gt(root / PAIRS_GT)
    assert (1547131046353776, 1547131046606586) in rows  # 16-digit stamps, not rounded
    pairs = oxford_pairs(scans, max_gap=10)
    assert len(pairs) == sum(11 - g for g in range(1, 11))
    first = pairs[0]  # source = scan 1 (later), target = scan 0: the row's T_dst_from_src
    np.testing.assert_allclose(first.T_gt, se2(2.402550, -0.022744, -0.011546), atol=1e-12)
    np.testing.assert_array_equal(first.T_prior, np.eye(4))
    far = next(p for p in pairs if p.source.index == 10 and p.target.index == 0)
    assert np.linalg.norm(far.T_gt[:2, 3]) == pytest.approx(19.4, abs=0.1)  # PROVENANCE.md
    # the convention is right only if GT aligns better than identity and than the inverse
    gt, ident = (
        inlier_fraction(first, first.T_gt, 0.3, 2),
        inlier_fraction(first, np.eye(4), 0.3, 2),
    )
    inv = inlier_fraction(first, np.linalg.inv(first.T_gt), 0.3, 2)
    assert gt > 0.6 and gt > ident + 0.1 and gt > inv + 0.1


def test_oxford_sparsify(shared_data: Path) -> None:
    scan = load_oxford_scans(shared_data / "oxford_radar_robotcar_tiny")[3]
    sparse = sparsify_scan(scan, k=1)
    assert 200 <= len(sparse) <= 400 and sparse.T_map_from_sensor_gt is not None
    az = np.floor((np.arctan2(scan.points[:, 1], scan.points[:, 0]) + np.pi) / (2 * np.pi) * 400)
    # each kept point is the strongest of its azimuth bin
    b = np.floor((np.arctan2(sparse.points[:, 1], sparse.points[:, 0]) + np.pi) / (2 * np.pi) * 400)
    for bin_, rcs in zip(b[:50], sparse.feature("rcs")[:50]):
        assert rcs == scan.feature("rcs")[az == bin_].max()
    r1 = sparsify_scan(scan, method="random", num_points=300, seed=4)
    assert len(r1) == 300
    np.testing.assert_array_equal(
        r1.points, sparsify_scan(scan, method="random", num_points=300, seed=4).points
    )


def test_astyx_frames(shared_data: Path) -> None:
    root = shared_data / "astyx_hires2019_radar"
    frames = load_astyx_frames(root, [0, 1, 545])
    assert [f.index for f in frames] == [0, 1, 545] and frames[0].feature_names == ("rcs", "v_r")
    assert 45 <= frames[0].feature("rcs").min() and frames[0].feature("rcs").max() <= 102
    txt = load_astyx_txt(root / "demo_radar_hires1/000000.txt")
    assert len(txt) > 1000 and txt.feature_names == ("rcs", "v_r")
    pair = astyx_synthetic_pairs(frames[:1], seed=1)[0]
    assert inlier_fraction(pair, pair.T_gt, 1e-4, 3) == 1.0


def test_threedmatch_demo_pairs_match_gt_log(shared_data: Path) -> None:
    pairs = load_demo_pairs(
        shared_data / "3dmatch_demo_pairs",
        ["geotransformer_redkitchen_0_6", "predator_redkitchen_21_34"],
    )
    gt = gt_log_dict(
        read_gt_log(shared_data / "3dmatch_benchmark/3DMatch/7-scenes-redkitchen/gt.log")
    )
    lo = gt_log_dict(
        read_gt_log(shared_data / "3dmatch_benchmark/3DLoMatch/7-scenes-redkitchen/gt.log")
    )
    geo, pred = pairs
    assert (geo.target.index, geo.source.index) == (0, 6)
    np.testing.assert_allclose(geo.T_gt, gt[(0, 6)], atol=1e-7)
    np.testing.assert_allclose(pred.T_gt, lo[(21, 34)], atol=1e-7)
    # "T maps fragment j into frame i": GT aligns the source onto the target (PROVENANCE: ~40 %)
    assert (
        inlier_fraction(geo, geo.T_gt, 0.0375, 3) > 0.3 > inlier_fraction(geo, np.eye(4), 0.0375, 3)
    )


def test_gt_log_round_trip(tmp_path: Path, shared_data: Path) -> None:
    src = shared_data / "3dmatch_benchmark/3DMatch/7-scenes-redkitchen/gt.log"
    entries = read_gt_log(src)
    assert entries[0][:3] == (0, 1, 60) and len(entries) > 100
    out = write_gt_log(tmp_path / "gt.log", entries)
    back = read_gt_log(out)
    assert [e[:3] for e in back] == [e[:3] for e in entries]
    for a, b in zip(entries, back):
        np.testing.assert_allclose(a.T_i_from_j, b.T_i_from_j, rtol=1e-8, atol=1e-12)


def test_gt_log_writer_without_data(tmp_path: Path) -> None:
    entries = [GtLogEntry(3, 7, 10, se2(1, 2, 0.5))]
    back = read_gt_log(write_gt_log(tmp_path / "g.log", entries))
    assert back[0][:3] == (3, 7, 10)
    np.testing.assert_allclose(back[0].T_i_from_j, entries[0].T_i_from_j, rtol=1e-8)
