"""direg align: the edges' gates and bridges, the pairs it mines, its registrations, and the
command on a small store (the pose graph itself: test_pose_graph.py)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from fleet_support import road_scans
from ros_support import write_untrained_checkpoint

from direg_core.config import DataConfig
from direg_core.evaluation.trajectory import ate
from direg_core.io.bag_writer import write_drive_bag
from direg_core.io.mining import ScanTable, cross_drive_ids
from direg_core.mapping.align import Fleet, build_graph, gnss_information, odometry_chain
from direg_core.mapping.config import AlignConfig
from direg_core.mapping.edges import Measured
from direg_core.mapping.graph import (
    EDGE_KINDS,
    PoseGraph,
    between,
    read_g2o,
)
from direg_core.mapping.optimize import solve
from direg_core.store.index import index_recordings

gtsam = pytest.importorskip("gtsam", reason="GTSAM (pip gtsam) is not installed")
REPO = Path(__file__).resolve().parents[1]
ODO, CROSS = EDGE_KINDS.index("odometry"), EDGE_KINDS.index("cross_drive")


def _fleet(n: int = 6) -> Fleet:
    rng = np.random.default_rng(1)
    gt = np.c_[np.arange(n) * 3.0, np.zeros(n), np.zeros(n)]
    gnss = gt + np.c_[rng.normal(0, 0.3, (n, 2)), np.zeros(n)]
    table = ScanTable(
        ["a"],
        np.zeros(n, np.int64),
        np.arange(n),
        np.arange(n) * 300_000_000,
        gnss[:, :2],
        gnss[:, 2],
        gnss[:, :2],
    )
    return Fleet(np.arange(n), table, gnss, gt)


def _measured(z: np.ndarray, ok: np.ndarray | None = None) -> Measured:
    m = len(z)
    return Measured(
        np.ones(m, bool) if ok is None else ok,
        z,
        np.repeat(np.eye(3)[None] * 1e-4, m, 0),
        np.full(m, 50),
        np.zeros(m),
        np.zeros(m),
        np.zeros(m, np.int64),
        Counter(),
    )


def _odometry_drift(gaps: list[int], seed: int, n: int = 80) -> float:
    """ATE (m) of one drive held only by odometry edges ``gaps`` apart, each with independent
    heading and position noise (GNSS almost off: only the edges shape the drive)."""
    rng = np.random.default_rng(seed)
    s = np.arange(n) * 2.5
    truth = np.c_[s, 0.001 * s**2, np.arctan(0.002 * s)]
    e = np.array([(k, k + g) for g in gaps for k in range(n - g)])
    sigma = np.array([0.05, 0.05, np.radians(0.3)])
    z = between(truth[e[:, 0]], truth[e[:, 1]]) + rng.normal(0, sigma, (len(e), 3))
    graph = PoseGraph(
        drive_names=["a"],
        drive=np.zeros(n, np.int64),
        index=np.arange(n),
        stamp=np.arange(n) * 250_000_000,
        initial=truth.copy(),
        prior=truth.copy(),
        prior_information=np.diag([1e-6, 1e-6, 1e-6]),
        edges=e,
        kind=np.full(len(e), ODO),
        z=z,
        information=np.repeat(np.diag(1 / sigma**2)[None], len(e), 0),
    )
    return ate(solve(graph, AlignConfig()).poses, truth)["rmse"]


def test_long_gap_odometry_edges_hold_the_heading_that_a_chain_of_short_ones_lets_drift() -> None:
    # Why align.odometry_gaps reaches 8 scans: every registration's heading error is its own
    # (the simulated fleet's consecutive edges correlate by -0.08), so a chain of gap-1 and gap-2
    # edges drifts like a random walk, and an edge spanning 8 scans measures that drift directly.
    short = np.mean([_odometry_drift([1, 2], seed) for seed in range(4)])
    long = np.mean([_odometry_drift([1, 2, 4, 8], seed) for seed in range(4)])
    assert long < 0.6 * short
    assert max(AlignConfig().odometry_gaps) >= 8


def test_registrations_split_and_join_pair_by_pair() -> None:
    m = _measured(np.arange(12.0).reshape(4, 3), np.array([True, False, True, True]))
    m.failures["inliers < registrar.min_inliers"] = 1
    part = m.take(np.array([True, False, False, True]))
    assert part.z.tolist() == [[0, 1, 2], [9, 10, 11]] and part.ok.tolist() == [True, True]
    back = m.take(np.array([1, 2])).join(part)
    assert back.z[:, 0].tolist() == [3, 6, 0, 9] and back.covariance.shape == (4, 3, 3)
    assert back.failures["inliers < registrar.min_inliers"] == 2  # counts add up


def test_a_slid_odometry_edge_is_gated_and_its_step_bridged_by_gnss() -> None:
    fleet = _fleet()
    rows = np.array([[k + 1, k] for k in range(5)])  # (source, target)
    z = between(fleet.gt[rows[:, 1]], fleet.gt[rows[:, 0]])
    z[2, 0] += 4.0  # step 2 -> 3 slid by a post
    ok = np.ones(5, bool)
    ok[4] = False  # step 4 -> 5 did not register
    graph, why = build_graph(fleet, rows, np.zeros(5, np.int64), _measured(z, ok), AlignConfig())
    assert why == {"odometry departs from the GNSS motion": 1}
    bridged = graph.edges[graph.of_kind("gnss_step")].tolist()
    assert bridged == [[2, 3], [4, 5]]
    chain = odometry_chain(graph)
    assert np.allclose(chain[:3], fleet.gnss[0] + fleet.gt[:3] - fleet.gt[0])  # exact steps


def test_a_cross_drive_edge_its_turned_views_disagree_on_is_gated() -> None:
    from direg_core.config import DiregConfig
    from direg_core.config_io import with_overrides
    from direg_core.errors import ConfigError

    fleet = _fleet(6)
    rows = np.array([[3, 0], [4, 1], [5, 2], [1, 0]])  # three cross-drive pairs, one odometry
    kinds = np.array([CROSS, CROSS, EDGE_KINDS.index("facing"), ODO])
    z = between(fleet.gt[rows[:, 1]], fleet.gt[rows[:, 0]])
    m = _measured(z)
    m.disagreeing[:] = [0, 1, 2, 2]  # of three views; odometry has its own gates
    _, why = build_graph(fleet, rows, kinds, m, AlignConfig())
    assert why == {"cross-drive views disagree > align.max_disagreeing_views": 2}
    _, why = build_graph(fleet, rows, kinds, m, AlignConfig(max_disagreeing_views=1))
    assert why == {"cross-drive views disagree > align.max_disagreeing_views": 1}
    with pytest.raises(ConfigError, match="align.max_disagreeing_views must be >= 0"):
        with_overrides(DiregConfig(), {"align.max_disagreeing_views": -1})


def test_an_odometry_edge_turned_away_from_the_gnss_heading_change_is_gated() -> None:
    fleet = _fleet(8)
    rows = np.array([[k + g, k] for g in (1, 4) for k in range(8 - g)])  # gaps 1 and 4
    z = between(fleet.gt[rows[:, 1]], fleet.gt[rows[:, 0]])
    gap = rows[:, 0] - rows[:, 1]
    flipped = np.flatnonzero(gap == 4)[1]
    z[flipped, 2] += np.pi  # RANSAC's typical wrong odometry pose: turned around, in place
    z[np.flatnonzero(gap == 1)[0], 2] += np.radians(2.5)  # within 3 deg: kept
    z[np.flatnonzero(gap == 4)[0], 2] += np.radians(5.0)  # within 3 deg x sqrt(4): kept
    kinds = np.zeros(len(rows), np.int64)
    graph, why = build_graph(fleet, rows, kinds, _measured(z), AlignConfig())
    assert why == {"odometry turns away from the GNSS heading change": 1}
    assert [rows[flipped, 1], rows[flipped, 0]] not in graph.edges.tolist()
    assert len(graph.edges) == len(rows) - 1  # every gap-1 step kept: no GNSS bridge
    _, why = build_graph(fleet, rows, kinds, _measured(z), AlignConfig(odometry_gate_deg=1.0))
    assert why == {"odometry turns away from the GNSS heading change": 3}
    from direg_core.config import DiregConfig
    from direg_core.config_io import with_overrides
    from direg_core.errors import ConfigError

    with pytest.raises(ConfigError, match="align.odometry_gate_deg must be > 0"):
        with_overrides(DiregConfig(), {"align.odometry_gate_deg": 0.0})


def test_gnss_fixes_are_inflated_for_their_correlation_time() -> None:
    fleet = _fleet()  # 0.3 s between scans
    receiver = AlignConfig(gnss_bias_m=1.2, gnss_walk_m=1.6, gnss_tau_s=30.0, gnss_prior_scale=1)
    info = gnss_information(fleet, receiver)
    assert np.isclose(1 / np.sqrt(info[0, 0]), 2.0 * np.sqrt(2 * 30.0 / 0.3))  # hypot(1.2, 1.6)
    plain = gnss_information(fleet, dataclasses.replace(receiver, gnss_tau_s=0.0))
    assert np.isclose(1 / np.sqrt(plain[0, 0]), 2.0)
    # align.gnss_prior_scale scales every axis's sigma, after the inflation
    scaled = gnss_information(fleet, dataclasses.replace(receiver, gnss_prior_scale=0.5))
    assert np.allclose(scaled, 4.0 * info)
    assert AlignConfig().gnss_prior_scale == 0.7  # the default: docs/RESULTS.md, 2026-12-24
    from direg_core.config import DiregConfig
    from direg_core.config_io import with_overrides
    from direg_core.errors import ConfigError

    with pytest.raises(ConfigError, match="align.gnss_prior_scale must be > 0"):
        with_overrides(DiregConfig(), {"align.gnss_prior_scale": 0.0})


def test_a_retired_gnss_option_names_its_replacement_and_old_checkpoints_load() -> None:
    from direg_core.config import DiregConfig
    from direg_core.config_io import from_dict, to_dict, without_retired
    from direg_core.errors import ConfigError

    old = to_dict(DiregConfig())
    old["align"]["gnss_sigma_m"] = 2.9  # what a checkpoint of an older direg holds
    with pytest.raises(ConfigError, match="gnss_sigma_m was replaced by align.gnss_bias_m"):
        from_dict(DiregConfig, old)
    assert from_dict(DiregConfig, without_retired(old)) == DiregConfig()


def _two_way_road() -> ScanTable:
    """Drive a east along y = 0, drive b west along y = 3.5, a scan every 3 m."""
    x = np.arange(0.0, 300.0, 3.0)
    n = len(x)
    xy = np.r_[np.c_[x, np.zeros(n)], np.c_[x[::-1], np.full(n, 3.5)]]
    yaw = np.r_[np.zeros(n), np.full(n, np.pi)]
    drive = np.repeat([0, 1], n)
    idx = np.r_[np.arange(n), np.arange(n)]
    return ScanTable(["a", "b"], drive, idx, idx * 300_000_000, xy, yaw, xy)


def test_drives_in_opposite_directions_are_paired_where_they_face_each_other() -> None:
    from direg_core.mapping.edges import edge_pairs

    table, mining = _two_way_road(), DataConfig().mining
    assert len(cross_drive_ids(table, mining, None)) == 0  # headings 180 deg apart
    rows, kinds = edge_pairs(table, mining, AlignConfig(facing_ahead_m=60.0))
    facing = rows[kinds == EDGE_KINDS.index("facing")]
    assert len(facing) > 100
    east = np.where(table.drive[facing[:, 0]] == 0, facing[:, 0], facing[:, 1])
    west = np.where(table.drive[facing[:, 0]] == 0, facing[:, 1], facing[:, 0])
    assert np.all(table.drive[east] == 0) and np.all(table.drive[west] == 1)
    ahead = table.xy[west, 0] - table.xy[east, 0]  # each sees the other in front of it
    assert np.all(np.abs(ahead - 60.0) <= mining.cross_drive_radius + 1e-9)
    _, none = edge_pairs(table, mining, AlignConfig(facing_ahead_m=0.0))
    assert EDGE_KINDS.index("facing") not in none


def test_training_mines_facing_pairs_only_when_asked_and_names_a_bad_distance() -> None:
    from direg_core.errors import ConfigError
    from direg_core.io.mining import mine_ids

    table, mining = _two_way_road(), DataConfig().mining
    assert sum(len(v) for v in mine_ids(table, mining).values()) == 0  # the default: none
    wide = dataclasses.replace(mining, facing_ahead_m=60.0, tile_size=1000.0)
    facing = np.concatenate(list(mine_ids(table, wide).values()))
    assert len(facing) > 100 and np.all(table.drive[facing[:, 0]] != table.drive[facing[:, 1]])
    with pytest.raises(ConfigError, match="data.mining.facing_ahead_m must be >= 0"):
        mine_ids(table, dataclasses.replace(mining, facing_ahead_m=-1.0))


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("align") / "bags"
    for k in range(2):
        write_drive_bag(root / f"drive_{k}", road_scans(f"drive_{k}", 20, seed=k))
    return root


def _align(*args: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "direg_core.cli", "align", *args]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)


def test_direg_align_writes_graph_trajectories_and_report(bags: Path, tmp_path: Path) -> None:
    store = tmp_path / "store"
    index_recordings([bags], store, DataConfig(), progress=False)
    ckpt = write_untrained_checkpoint(tmp_path / "model.pt", step=0)
    out = tmp_path / "align"
    done = _align(str(store), "--checkpoint", str(ckpt), "--out", str(out))
    assert done.returncode == 0, done.stderr[-3000:]
    assert "direg align: 40 scans" in done.stdout and "ATE RMSE" in done.stdout
    assert len(read_g2o(out / "graph.g2o").vertices) == 41
    for kind in ("gnss", "odometry", "optimised"):
        files = sorted(p.name for p in (out / "trajectories" / kind).iterdir())
        assert files == ["drive_0.tum", "drive_1.tum"]
    summary = json.loads((out / "align.json").read_text())
    assert set(summary["errors"]) == {"gnss", "odometry", "optimised"}
    untied = summary["untied"]
    assert untied["scans_in_stretches"] == sum(s["scans"] for s in untied["stretches"])
    assert all(s["length_m"] >= untied["min_length_m"] for s in untied["stretches"])
    assert f"{untied['tied_scans']} of 40 scans are tied" in (out / "report.md").read_text()
    gaps = AlignConfig().odometry_gaps  # 2 drives of 20 scans: 20 - g pairs per gap each
    assert summary["edges"]["odometry"]["pairs"] == 2 * sum(20 - g for g in gaps)
    assert "| optimised |" in (out / "report.md").read_text()
    assert (out / "trajectories.png").stat().st_size > 10_000


def test_direg_align_indexes_recordings_and_names_a_bad_source(bags: Path, tmp_path: Path) -> None:
    ckpt = write_untrained_checkpoint(tmp_path / "model.pt", step=0)
    out = tmp_path / "align"
    sets = ["--set", "align.odometry_gaps=[1]", "--set", "data.mining.max_pairs_per_scan=1"]
    done = _align(str(bags), "--checkpoint", str(ckpt), "--out", str(out), *sets)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (out / "store" / "store.json").is_file() and (out / "graph.g2o").is_file()
    empty = tmp_path / "empty"
    empty.mkdir()
    bad = _align(str(empty), "--checkpoint", str(ckpt), "--out", str(tmp_path / "x"))
    assert bad.returncode == 2 and "Traceback" not in bad.stderr, bad.stderr[-2000:]
    # A 3-D model (LiDAR, 3DMatch) is refused by name, not projected onto SE(2) without a word.
    from direg_core.config_io import load_config

    lidar = write_untrained_checkpoint(tmp_path / "3d.pt", step=0, cfg=load_config("3dmatch"))
    bad = _align(str(out / "store"), "--checkpoint", str(lidar), "--out", str(tmp_path / "y"))
    assert bad.returncode == 2 and "Traceback" not in bad.stderr, bad.stderr[-2000:]
    assert "3-D model (voxel.dim 3)" in bad.stderr and "SE(3)" in bad.stderr


def test_registrations_are_reused_only_for_the_same_key(tmp_path: Path) -> None:
    from direg_core.mapping.edges import load_registrations, save_registrations

    z = np.array([[3.0, 0.1, 0.01], [2.9, -0.1, 0.0]])
    m = _measured(z, ok=np.array([True, False]))
    m.failures["inliers < registrar.min_inliers"] += 1
    rows, kinds = np.array([[1, 0], [2, 1]]), np.array([ODO, CROSS])
    path = save_registrations(tmp_path / "registrations.npz", "key-a", rows, kinds, m)
    got = load_registrations(path, "key-a")
    assert got is not None
    r, k, m2 = got
    assert np.array_equal(r, rows) and np.array_equal(k, kinds) and np.array_equal(m2.z, z)
    assert m2.failures == m.failures and m2.ok.tolist() == [True, False]
    assert load_registrations(path, "key-b") is None  # another checkpoint or store
    assert load_registrations(tmp_path / "none.npz", "key-a") is None


@pytest.fixture
def worker_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An untrained checkpoint for ``edges._start`` in this process, with no store to open; the
    worker's registrars are restored after the test."""
    from types import SimpleNamespace

    from direg_core.mapping import edges

    monkeypatch.setattr(edges, "ScanStore", lambda root: SimpleNamespace(root=root))
    for name in ("registrars", "store", "check_cycle"):  # _start sets them: restored after
        monkeypatch.setattr(edges._Worker, name, getattr(edges._Worker, name))
    return write_untrained_checkpoint(tmp_path / "model.pt", step=0)


def test_odometry_registrations_are_refined_by_icp_and_cross_drive_ones_are_not(
    worker_checkpoint: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from types import SimpleNamespace

    from direg_core.config import DiregConfig
    from direg_core.config_io import with_overrides
    from direg_core.errors import ConfigError
    from direg_core.mapping import edges

    ckpt = worker_checkpoint

    for icp_m in (0.5, 0.0):
        edges._start(str(ckpt), "store", "cpu", 1, AlignConfig(odometry_icp_m=icp_m))
        regs = edges._Worker.registrars
        icp = regs[ODO].cfg.icp
        assert icp.enabled == (icp_m > 0)
        if icp_m:
            assert icp.max_correspondence_distance == icp_m
        for kind in ("cross_drive", "facing"):  # the checkpoint's setting: radar has none
            assert not regs[EDGE_KINDS.index(kind)].cfg.icp.enabled, kind
    # Cached registrations are not reused across the option.
    store = SimpleNamespace(drive_key=lambda: [["drive_0", 20]])
    mining = DiregConfig().data.mining
    keys = {
        edges.registration_key(store, ckpt, mining, AlignConfig(odometry_icp_m=d)) for d in (0.5, 0)
    }
    assert len(keys) == 2
    # ... nor across the registrar's options the same checkpoint file resolves to (a default
    # that changed since it was written)
    import direg_core.training.checkpoint as checkpoint_module

    before = edges.registration_key(store, ckpt, mining, AlignConfig())
    paper = with_overrides(DiregConfig(), {"registrar.source_frame": "prior"})
    monkeypatch.setattr(
        checkpoint_module, "load_checkpoint", lambda path: SimpleNamespace(config=paper)
    )
    assert edges.registration_key(store, ckpt, mining, AlignConfig()) != before
    with pytest.raises(ConfigError, match="align.odometry_icp_m must be >= 0"):
        with_overrides(DiregConfig(), {"align.odometry_icp_m": -1.0})


def test_a_chunk_reads_each_scan_once_and_computes_its_features_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, forwarded: list[int]
) -> None:
    from types import SimpleNamespace

    from direg_core.mapping import edges

    scans = road_scans("drive_0", 8, seed=0)
    reads: Counter[int] = Counter()

    def scan(i: int):  # a fresh object per read, as the store's
        reads[i] += 1
        return dataclasses.replace(scans[i])

    monkeypatch.setattr(edges, "ScanStore", lambda root: SimpleNamespace(root=root, scan=scan))
    for name in ("registrars", "store", "check_cycle"):  # _start sets them: restored after
        monkeypatch.setattr(edges._Worker, name, getattr(edges._Worker, name))
    ckpt = write_untrained_checkpoint(tmp_path / "model.pt", step=0)
    edges._start(str(ckpt), "store", "cpu", 1, AlignConfig(views=1, odometry_views=1))
    # odometry at gaps 1 and 2 over 6 scans: 9 pairs, 18 pair ends, 6 scans
    rows = np.array([[s, s + g, ODO] for g in (1, 2) for s in range(6 - g)])
    assert len(edges._register(rows)) == 9
    assert sorted(reads) == list(range(6)) and set(reads.values()) == {1}
    assert forwarded == [6]
    # with align.odometry_views 3 each source scan (0-4) adds its two turned views, once
    edges._start(str(ckpt), "store", "cpu", 1, AlignConfig(views=1, odometry_views=3))
    forwarded.clear()
    assert len(edges._register(rows)) == 9
    assert forwarded == [6 + 2 * 5]
    # align.views turns the cross-drive and facing pairs' sources, not the odometry's
    edges._start(str(ckpt), "store", "cpu", 1, AlignConfig(views=3, odometry_views=1))
    forwarded.clear()
    assert len(edges._register(rows)) == 9
    assert forwarded == [6]


def test_the_registration_settings_of_set_reach_every_worker_and_the_cache_key(
    worker_checkpoint: Path,
) -> None:
    from types import SimpleNamespace

    from direg_core.config import DiregConfig
    from direg_core.config_io import with_overrides, with_registration
    from direg_core.errors import ConfigError
    from direg_core.mapping import edges
    from direg_core.mapping.align import register_fleet
    from direg_core.training.checkpoint import load_checkpoint

    ckpt = worker_checkpoint

    gate = {"registrar": {"min_inliers": 7}}
    edges._start(str(ckpt), "store", "cpu", 1, AlignConfig(views=2, odometry_views=1), gate)
    regs = edges._Worker.registrars.values()
    assert {r.cfg.registrar.min_inliers for r in regs} == {7}
    # align.views, whatever the checkpoint's; odometry: align.odometry_views
    assert edges._Worker.registrars[CROSS].cfg.registrar.views == 2
    assert edges._Worker.registrars[EDGE_KINDS.index("facing")].cfg.registrar.views == 2
    assert edges._Worker.registrars[ODO].cfg.registrar.views == 1
    assert edges._Worker.registrars[ODO].cfg.icp.enabled  # align's own odometry settings stay
    store = SimpleNamespace(drive_key=lambda: [["drive_0", 20]])
    mining = DiregConfig().data.mining
    own = load_checkpoint(ckpt).config
    keys = {
        edges.registration_key(store, ckpt, mining, AlignConfig(views=v), with_registration(own, g))
        for v, g in ((3, None), (3, gate), (1, None))
    }
    keys.add(edges.registration_key(store, ckpt, mining, AlignConfig(odometry_views=1), own))
    assert len(keys) == 4
    with pytest.raises(ConfigError, match=r"train\.\*"):
        with_registration(own, {"train": {"lr": 0.1}})
    with pytest.raises(ConfigError, match="set align.views instead"):
        register_fleet(store, ckpt, mining, AlignConfig(), registration={"registrar": {"views": 2}})
    with pytest.raises(ConfigError, match="align.views must be >= 1"):
        with_overrides(DiregConfig(), {"align.views": 0})
    with pytest.raises(ConfigError, match="align.odometry_views must be >= 1"):
        with_overrides(DiregConfig(), {"align.odometry_views": 0})
