"""The radar simulator: determinism, sensor limits, pose consistency, GNSS, traffic, output files.

A small world (one city block, short rural road and highway, three drives) keeps this file fast.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from direg_core.config import DiregConfig, PairMiningConfig
from direg_core.config_io import load_config
from direg_core.errors import ConfigError, DiregInputError
from direg_core.sim.config import SimConfig
from direg_core.sim.drives import FEATURE_NAMES, SimDrive, simulate_drive, simulate_fleet
from direg_core.sim.gnss import expected_error_std, gauss_markov, gnss_errors
from direg_core.sim.radar import _occlusion, _visible
from direg_core.sim.record import META_FILE, DriveJob, pair_report, run_drive, simulate
from direg_core.sim.scene import DRIVE_ID_BASE, Cls
from direg_core.sim.world import simulate_world
from direg_core.transforms import apply, invert, is_rigid


def small_config(seed: int = 0, **radar: object) -> SimConfig:
    cfg = SimConfig(seed=seed)
    cfg.world.city_grid, cfg.world.city_block = 2, 150.0
    cfg.world.rural_length, cfg.world.highway_length = 400.0, 600.0
    cfg.fleet.num_drives, cfg.fleet.num_cars = 3, 2
    cfg.fleet.record_every = 8  # half the default scan rate: fewer scans, same physics
    for k, v in radar.items():
        setattr(cfg.radar, k, v)
    return cfg


@pytest.fixture(scope="module")
def sim() -> tuple[SimConfig, object, list[SimDrive]]:
    cfg = small_config()
    world = simulate_world(cfg)
    return cfg, world, simulate_fleet(cfg, world)


def test_same_seed_same_drives_other_seed_differs(sim) -> None:
    cfg, world, drives = sim
    again = simulate_drive(cfg, simulate_world(cfg), 1).scans
    assert len(again) == len(drives[1].scans)
    for a, b in zip(again[::25], drives[1].scans[::25]):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.features, b.features)
        np.testing.assert_array_equal(a.T_map_from_sensor_coarse, b.T_map_from_sensor_coarse)
    other = simulate_world(small_config(seed=1))
    assert not np.array_equal(other.static.xy[:100], world.static.xy[:100])


def test_scans_are_well_formed(sim) -> None:
    cfg, _, drives = sim
    assert len({d.name for d in drives}) == len(drives) == cfg.fleet.num_drives
    for d in drives:
        stamps = np.array([s.stamp_ns for s in d.scans])
        assert np.all(np.diff(stamps) > 0)
        # scans are kept every record_every frames of the ~13 Hz radar
        dt = np.median(np.diff(stamps)) * 1e-9
        assert dt == pytest.approx(cfg.fleet.record_every / cfg.radar.rate_hz, rel=1e-3)
        for s in d.scans[::10]:
            assert s.feature_names == FEATURE_NAMES and s.frame_id == "radar"
            assert s.drive == d.name and np.all(s.points[:, 2] == 0)
            assert is_rigid(s.T_map_from_sensor_gt) and is_rigid(s.T_map_from_sensor_coarse)


def test_detection_counts_in_range(sim) -> None:
    cfg, _, drives = sim
    counts = np.array([len(s) for d in drives for s in d.scans])
    assert counts.max() <= cfg.radar.max_detections
    assert 80 <= counts.mean() <= 450, counts.mean()  # "a few hundred" per scan
    assert np.percentile(counts, 5) >= 20


def test_detections_respect_field_of_view_and_range(sim) -> None:
    cfg, _, drives = sim
    pts = np.concatenate([s.points[:, :2] for d in drives for s in d.scans])
    r = np.hypot(pts[:, 0], pts[:, 1])
    az = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
    # measurement noise may push a detection a little past the limits, no further
    assert r.max() <= cfg.radar.max_range + 2.0
    assert np.abs(az).max() <= cfg.radar.fov_deg / 2 + 3.0
    assert np.mean(r > 60) > 0.05  # far targets are seen too, not just the near field


def test_static_landmark_maps_to_one_world_point_under_gt(sim) -> None:
    _, world, drives = sim
    seen: dict[int, list[np.ndarray]] = {}
    for d in drives:
        for s, det in zip(d.scans[::3], d.detections[::3]):
            m = (
                (det.source >= 0)
                & (det.source < DRIVE_ID_BASE)
                & np.isin(det.cls, [Cls.POLE, Cls.SIGN, Cls.TRUNK, Cls.CORNER])
            )
            p = apply(s.T_map_from_sensor_gt, s.points[m, :2])
            for sid, q in zip(det.source[m], p):
                seen.setdefault(int(sid), []).append(q)
    err = []
    for sid, qs in seen.items():
        if len(qs) >= 2:
            qs = np.array(qs)
            err.extend(np.linalg.norm(qs - world.static.xy[sid], axis=1))
    err = np.array(err)
    assert len(err) > 200
    # noise only: range ~0.1 m, azimuth 0.25 deg growing with range (1 m at 150 m)
    assert np.median(err) < 0.35 and np.percentile(err, 95) < 1.5


def test_gauss_markov_has_configured_std_and_correlation() -> None:
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 60_000.0, 1.0)
    x = gauss_markov(t, 2.5, 30.0, rng)
    assert np.std(x) == pytest.approx(2.5, rel=0.1)
    lag = np.corrcoef(x[:-30], x[30:])[0, 1]
    assert lag == pytest.approx(np.exp(-1.0), abs=0.08)


def test_gnss_errors_match_config_over_many_drives() -> None:
    cfg = SimConfig().gnss
    rng = np.random.default_rng(1)
    e = np.concatenate([gnss_errors(np.arange(0.0, 200.0, 1.0), cfg, rng) for _ in range(300)])
    pos_std, head_std = expected_error_std(cfg)
    assert np.std(e[:, :2]) == pytest.approx(pos_std, rel=0.15)
    assert np.degrees(np.std(e[:, 2])) == pytest.approx(head_std, rel=0.15)


def test_drives_coarse_pose_error_is_metres_and_degrees(sim) -> None:
    _, _, drives = sim
    dp = np.concatenate([d.base_coarse[:, :2] - d.base_gt[:, :2] for d in drives])
    dyaw = np.degrees(np.concatenate([d.base_coarse[:, 2] - d.base_gt[:, 2] for d in drives]))
    assert 0.5 < np.sqrt(np.mean(dp**2)) < 10.0
    assert 0.5 < np.sqrt(np.mean(dyaw**2)) < 15.0
    # the coarse sensor pose is the GT pose moved by the base error, through the same mount
    s = drives[0].scans[5]
    T_err = s.T_map_from_sensor_coarse @ invert(s.T_map_from_sensor_gt)
    assert np.degrees(abs(np.arctan2(T_err[1, 0], T_err[0, 0]))) == pytest.approx(
        abs(dyaw[5]), abs=1e-6
    )


def test_moving_traffic_is_filtered_by_default_and_kept_on_request(sim) -> None:
    _, world, drives = sim
    assert not any(d.moving.any() for drive in drives for d in drive.detections)
    kept = simulate_drive(small_config(keep_moving=True), world, 0).detections
    moving = np.concatenate([d.moving for d in kept])
    cls = np.concatenate([d.cls for d in kept])
    assert np.sum(moving & (cls == Cls.TRAFFIC)) > 20
    # what the Doppler check flags is traffic and random-Doppler false alarms, not the scene
    assert np.mean(np.isin(cls[moving], [Cls.TRAFFIC, Cls.FALSE_ALARM])) > 0.95
    assert np.mean(moving[cls == Cls.POLE]) < 0.05


def test_occlusion_hides_points_behind_a_wall_but_not_the_wall() -> None:
    A, B = np.array([[10.0, -5.0]]), np.array([[10.0, 5.0]])
    bin_w = np.radians(0.5)
    occ = _occlusion(A, B, np.array([7]), np.radians(60), bin_w)
    pts = np.array([[20.0, 0.0], [20.0, 15.0], [10.0, 2.0]])
    r, az = np.hypot(pts[:, 0], pts[:, 1]), np.arctan2(pts[:, 1], pts[:, 0])
    vis = _visible(r, az, np.array([-1, -1, 7]), occ, bin_w)
    assert vis.tolist() == [False, True, True]


def test_bad_world_parameters_are_named() -> None:
    cfg = small_config()
    cfg.world.highway_length = 50.0
    with pytest.raises(DiregInputError, match="highway_length"):
        simulate_world(cfg)


def test_sim_options_load_from_yaml_overrides() -> None:
    cfg = load_config(
        overrides={"sim": {"radar": {"max_range": 100.0}, "fleet": {"num_drives": 8}}}
    )
    assert cfg.sim.radar.max_range == 100.0 and cfg.sim.fleet.num_drives == 8
    with pytest.raises(ConfigError, match="sim.radar"):
        load_config(overrides={"sim": {"radar": {"range_max": 1}}})
    assert dataclasses.asdict(DiregConfig().sim)["seed"] == 0


def test_train_seeds_add_other_worlds_to_the_training_split_only() -> None:
    from direg_core.io.pairs import mine_pairs
    from direg_core.sources import simulated_scans, training_pairs

    one = DiregConfig(sim=small_config())
    two = DiregConfig(sim=dataclasses.replace(small_config(), train_seeds=[2]))
    base, both = training_pairs(one), training_pairs(two)
    scans = simulated_scans(DiregConfig(sim=small_config(seed=2)))
    for scan in scans:  # the other world's drives are named by their world
        scan.drive = "seed2/" + scan.drive
    other = mine_pairs(scans, one.data.mining)
    names = lambda pairs: [p.name for p in pairs]  # noqa: E731
    assert names(both["val"]) == names(base["val"]) and names(both["test"]) == names(base["test"])
    assert len(other["train"]) > 0
    # each world is mined alone: no pair joins a scan of one world with a scan of the other
    assert names(both["train"]) == names(base["train"]) + names(other["train"])
    assert len(set(names(both["train"]))) == len(both["train"])
    for bad in ([0], [2, 2]):
        with pytest.raises(ConfigError, match="sim.train_seeds"):
            load_config(overrides={"sim": {"train_seeds": bad}})
    two.data.source, two.data.paths = "bags", ["recorded"]
    with pytest.raises(DiregInputError, match="sim.train_seeds"):  # not silently ignored
        training_pairs(two)


def test_simulate_writes_readable_bags_metadata_and_png(sim, tmp_path) -> None:
    bags = pytest.importorskip("direg_core.io.bags")

    cfg = small_config()
    cfg.fleet.num_drives = 2
    summary = simulate(cfg, tmp_path / "mcap")
    assert summary.png.is_file() and summary.png.stat().st_size > 10_000
    assert summary.metadata.is_file() and len(summary.bags) == 2
    assert "pairs" in str(summary) and "drive_00" in str(summary)
    mem = [d.scans for d in sim[2]]  # drive 0 does not depend on how many drives follow
    read = bags.read_scans(summary.bags[0])
    assert len(read) == len(mem[0])
    a, b = read[7], mem[0][7]
    np.testing.assert_allclose(a.points, b.points, atol=1e-5)
    np.testing.assert_allclose(a.feature("rcs"), b.feature("rcs"), atol=1e-5)
    np.testing.assert_allclose(a.T_map_from_sensor_gt, b.T_map_from_sensor_gt, atol=1e-6)
    np.testing.assert_allclose(a.T_map_from_sensor_coarse, b.T_map_from_sensor_coarse, atol=1e-6)
    # pairs mined on the pose-only scans the workers hand back are the pairs of the full drives;
    # the overlap of the sampled pairs, on points read back from the bags, is the in-memory one
    full = pair_report([s for d in sim[2][:2] for s in d.scans], PairMiningConfig())[1]
    assert summary.pair_stats["train"]["n_pairs"] > 0
    for split, st in summary.pair_stats.items():
        ref = full[split]
        assert st["n_pairs"] == ref["n_pairs"] and st["n_drives"] == ref["n_drives"]
        if st["n_pairs"]:
            assert st["distance_mean"] == pytest.approx(ref["distance_mean"])
            assert st["prior_translation_error_p90"] == pytest.approx(
                ref["prior_translation_error_p90"]
            )
            assert 0 < st["overlap_mean"] <= 1
            assert st["overlap_mean"] == pytest.approx(ref["overlap_mean"], abs=0.02)
    cfg.fleet.num_drives = 1
    sq = simulate(cfg, tmp_path / "sqlite", storage="sqlite3")
    assert len(bags.read_scans(sq.bags[0])) == len(mem[0])


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(f.relative_to(root)): f.read_bytes()
        for f in sorted(root.rglob("*"))
        if f.is_file() and f.name != META_FILE  # sim_meta.json holds timings and the worker count
    }


def test_simulate_gives_the_same_bags_with_one_or_two_workers(tmp_path) -> None:
    bags = pytest.importorskip("direg_core.io.bags")

    cfg = small_config()
    cfg.fleet.num_drives = 2
    cfg.fleet.record_every = 16  # fewer scans: a fast test
    one = simulate(cfg, tmp_path / "one", workers=1)
    two = simulate(cfg, tmp_path / "two", workers=2)
    assert json.loads(two.metadata.read_text())["workers"] == 2
    names = [d["name"] for d in one.drives]
    assert [b.name for b in one.bags] == [b.name for b in two.bags] == names
    assert one.drives == two.drives and one.detections_per_scan == two.detections_per_scan
    assert json.dumps(one.pair_stats) == json.dumps(two.pair_stats)  # NaN == NaN as text
    a, b = _files(one.out_dir), _files(two.out_dir)
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)  # byte for byte
    for p, q in zip(one.bags, two.bags):
        sa, sb = bags.read_scans(p), bags.read_scans(q)
        assert len(sa) == len(sb) > 0
        for x, y in zip(sa, sb):
            assert x.stamp_ns == y.stamp_ns
            np.testing.assert_array_equal(x.points, y.points)
            np.testing.assert_array_equal(x.features, y.features)
            np.testing.assert_array_equal(x.T_map_from_sensor_gt, y.T_map_from_sensor_gt)
            np.testing.assert_array_equal(x.T_map_from_sensor_coarse, y.T_map_from_sensor_coarse)


def test_drive_job_hands_back_poses_without_points(sim, tmp_path) -> None:
    pytest.importorskip("direg_core.io.bags")
    cfg, world, drives = sim
    r = run_drive(DriveJob(cfg, world, tmp_path, "mcap"), 1)
    full = drives[1]
    assert r.bag == tmp_path / full.name and r.info["scans"] == len(full.scans)
    assert r.detections_per_scan.tolist() == [len(s) for s in full.scans]
    assert r.drive.detections == [] and all(s.points.shape == (0, 3) for s in r.drive.scans)
    np.testing.assert_array_equal(r.drive.base_coarse, full.base_coarse)
    for a, b in zip(r.drive.scans, full.scans):
        assert (a.stamp_ns, a.drive, a.index) == (b.stamp_ns, b.drive, b.index)
        np.testing.assert_array_equal(a.T_map_from_sensor_gt, b.T_map_from_sensor_gt)
        np.testing.assert_array_equal(a.T_map_from_sensor_coarse, b.T_map_from_sensor_coarse)
