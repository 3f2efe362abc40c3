"""Fleet data: bad messages skipped and counted, damaged and topic-less recordings reported, the
scan store indexed incrementally and safely, and training from it equal to training in memory."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fleet_support import road_scans

from direg_core.cli import main
from direg_core.cloud import Scan
from direg_core.config import DataConfig, DiregConfig
from direg_core.io.bag_writer import _odometry, write_drive_bag
from direg_core.io.bags import ODOMETRY, POINTCLOUD2, BagError, BagReader
from direg_core.io.mining import CHUNK, ScanTable, mine_ids
from direg_core.io.pairs import mine_pairs, scan_table
from direg_core.io.pointcloud2_encode import default_typestore, scan_to_pointcloud2
from direg_core.sources import training_pairs
from direg_core.store.index import index_recordings
from direg_core.store.pairs import StorePairs, mined_for, store_splits
from direg_core.store.scan_store import ScanStore, is_store

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("fleet")
    for k in range(3):
        write_drive_bag(root / f"drive_{k}", road_scans(f"drive_{k}", 36, seed=k))
    return root


def _index(paths: list[Path], out: Path, **kw: Any) -> Any:
    return index_recordings(paths, out, DataConfig(), progress=False, **kw)


# ---------------------------------------------------------------------------------------------
# Bad input in a fleet
# ---------------------------------------------------------------------------------------------
def _bad(msg: Any, kind: str, ts: Any) -> Any:
    """A copy of a PointCloud2 broken the way real drivers and converters break them."""
    F = ts.types["sensor_msgs/msg/PointField"]
    if kind == "data_size":
        return dataclasses.replace(msg, data=msg.data[:-7])
    if kind == "missing_field":
        fields = [F(name="q" if f.name == "x" else f.name, offset=f.offset,
                    datatype=f.datatype, count=f.count) for f in msg.fields]  # fmt: skip
        return dataclasses.replace(msg, fields=fields)
    if kind == "bad_layout":  # a field named twice
        return dataclasses.replace(msg, fields=[*msg.fields, msg.fields[0]])
    if kind == "no_finite_points":
        data = np.frombuffer(msg.data, np.float32).copy()
        data[:] = np.nan
        return dataclasses.replace(msg, data=data.view(np.uint8))
    raise AssertionError(kind)


SCHEDULE = ["ok"] * 27 + ["undecodable"] * 3 + ["data_size"] * 3 + ["missing_field"] * 3
SCHEDULE += ["bad_layout"] * 2 + ["no_finite_points"] * 2


def write_messy_bag(path: Path) -> tuple[list[Scan], dict[str, int]]:
    """40 messages on /radar/points: 27 good or odd-but-valid, 13 malformed; odometry beside."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = default_typestore()
    order = list(np.random.default_rng(3).permutation(SCHEDULE))
    scans = road_scans("messy", len(order), seed=9)
    good: list[Scan] = []
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        pc = w.add_connection("/radar/points", POINTCLOUD2, typestore=ts)
        od = w.add_connection("/gnss/odom", ODOMETRY, typestore=ts)
        for kind, scan in zip(order, scans):
            odom = _odometry(ts, scan.stamp_ns, scan.T_map_from_sensor_coarse, "map", "radar")
            w.write(od, scan.stamp_ns, bytes(ts.serialize_cdr(odom, ODOMETRY)))
            if kind == "ok" and scan.index % 5 == 0:  # odd but valid: a few NaN points
                scan.points[:3] = np.nan
            msg = scan_to_pointcloud2(scan, typestore=ts)
            raw = bytes(ts.serialize_cdr(msg, POINTCLOUD2))
            if kind == "undecodable":
                raw = raw[:25]
            elif kind != "ok":
                raw = bytes(ts.serialize_cdr(_bad(msg, kind, ts), POINTCLOUD2))
            w.write(pc, scan.stamp_ns, raw)
            if kind == "ok":
                good.append(scan)
    counts: dict[str, int] = {}
    for kind in order:
        if kind != "ok":
            counts[kind] = counts.get(kind, 0) + 1
    return good, counts


def test_mixed_recording_gives_its_good_scans_and_counts_the_rest(tmp_path: Path) -> None:
    good, counts = write_messy_bag(tmp_path / "messy")
    reader = BagReader(tmp_path / "messy")
    scans = list(reader)
    assert len(scans) == len(good) == 27
    for s, g in zip(scans, good):
        finite = np.isfinite(g.points).all(axis=1)
        np.testing.assert_array_equal(s.points, g.points[finite])
        np.testing.assert_array_equal(s.features, g.features[finite])
        assert s.T_map_from_sensor_coarse is not None
    report = reader.reports[str(tmp_path / "messy")]
    assert report.status == "ok" and report.scans == 27 and report.skipped == counts
    with pytest.raises(BagError, match="message 1 on /radar/points|cannot decode message"):
        list(BagReader(tmp_path / "messy", strict=True))
    # the index stores the same scans and reports the same counts
    summary = _index([tmp_path / "messy"], tmp_path / "store")
    (rec,) = json.loads((tmp_path / "store" / "report.json").read_text())["recordings"]
    assert rec["scans"] == 27 and rec["skipped"] == counts and rec["status"] == "ok"
    assert summary.problems == 13
    assert main(["index", str(tmp_path / "messy"), "--out", str(tmp_path / "s2"), "--strict"]) == 2


def test_truncated_recording_is_partial_with_the_scans_before_the_cut(tmp_path: Path) -> None:
    scans = road_scans("cut", 900, seed=4)  # 1.7 MB in 1 MB MCAP chunks: the first survives
    bag = write_drive_bag(tmp_path / "cut", scans)
    mcap = next(bag.glob("*.mcap"))
    with open(mcap, "r+b") as f:
        f.truncate(mcap.stat().st_size * 4 // 5)
    reader = BagReader(bag)
    back = list(reader)
    report = reader.reports[str(bag)]
    assert report.status == "partial" and "reading stopped" in report.reason
    assert 100 < len(back) < 900 and report.scans == len(back)
    for b, s in zip(back, scans):  # a prefix of the drive, whole
        np.testing.assert_array_equal(b.points, s.points)
        np.testing.assert_allclose(b.T_map_from_sensor_gt, s.T_map_from_sensor_gt, atol=1e-9)
    with pytest.raises(BagError, match="damaged"):
        list(BagReader(bag, strict=True))
    _index([bag], tmp_path / "store")
    (rec,) = json.loads((tmp_path / "store" / "report.json").read_text())["recordings"]
    assert rec["status"] == "partial" and rec["scans"] == len(back)
    assert len(ScanStore(tmp_path / "store")) == len(back)


def test_recording_without_gnss_is_skipped_with_its_topics_named(tmp_path: Path) -> None:
    scans = road_scans("nognss", 5, seed=5)
    for s in scans:
        s.T_map_from_sensor_coarse = None
    bag = write_drive_bag(tmp_path / "nognss", scans)
    # a reader that does not need GNSS reads it (the odometry pass saw no connection at all)
    back = list(BagReader(bag))
    assert len(back) == 5 and all(s.T_map_from_sensor_coarse is None for s in back)
    assert all(s.T_map_from_sensor_gt is not None for s in back)
    _index([bag], tmp_path / "store")
    (rec,) = json.loads((tmp_path / "store" / "report.json").read_text())["recordings"]
    assert rec["status"] == "skipped" and rec["scans"] == 0
    assert "no coarse-pose topic '/gnss/odom'" in rec["reason"]
    assert "closest: '/ground_truth/odom'" in rec["reason"] and "/radar/points" in rec["reason"]
    assert len(ScanStore(tmp_path / "store")) == 0


# ---------------------------------------------------------------------------------------------
# The store
# ---------------------------------------------------------------------------------------------
def test_store_holds_the_recordings_scans_exactly(fleet: Path, tmp_path: Path) -> None:
    _index([fleet], tmp_path / "store", workers=2)
    store = ScanStore(tmp_path / "store")
    mem = list(BagReader(fleet))
    assert len(store) == len(mem) == 108 and is_store(tmp_path / "store")
    for gid in (0, 35, 36, 107):
        a, b = store.scan(gid), mem[gid]
        assert (a.drive, a.index, a.stamp_ns, a.frame_id) == (b.drive, b.index, b.stamp_ns, "radar")
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.features, b.features)
        np.testing.assert_array_equal(a.T_map_from_sensor_coarse, b.T_map_from_sensor_coarse)
        np.testing.assert_array_equal(a.T_map_from_sensor_gt, b.T_map_from_sensor_gt)


def test_second_index_adds_only_new_recordings(fleet: Path, tmp_path: Path) -> None:
    bags = sorted(fleet.iterdir())
    first = _index(bags[:2], tmp_path / "store")
    assert first.already == 0 and len(first.reports) == 2
    mined = json.loads((tmp_path / "store" / "pairs" / "mining.json").read_text())
    assert [d[0] for d in mined["drives"]] == ["drive_0", "drive_1"]
    again = _index(bags, tmp_path / "store")
    assert again.already == 2 and [r["drive"] for r in again.reports] == ["drive_2"]
    assert len(ScanStore(tmp_path / "store")) == 108
    mined = json.loads((tmp_path / "store" / "pairs" / "mining.json").read_text())
    assert len(mined["drives"]) == 3  # mined again over the grown store
    report = json.loads((tmp_path / "store" / "report.json").read_text())
    assert sum(r.get("indexed_earlier", False) for r in report["recordings"]) == 2


def test_sigkilled_index_is_completed_by_the_next_run(tmp_path: Path) -> None:
    bags = []
    for k in range(6):
        bags.append(write_drive_bag(tmp_path / "bags" / f"d{k}", road_scans(f"d{k}", 150, k)))
    store = tmp_path / "store"
    cmd = [sys.executable, "-m", "direg_core.cli", "index", str(tmp_path / "bags")]
    cmd += ["--out", str(store), "--workers", "1"]
    proc = subprocess.Popen(cmd, cwd=REPO, start_new_session=True, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        done = [p for p in (store / "drives").glob("d*") if (p / "drive.json").is_file()]
        if done and list((store / "drives").glob(".partial-*")):
            break  # one drive complete, the next half written
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    killed = ScanStore(store)
    assert 1 <= len(killed.drives) < 6, "the kill should land mid-run"
    for d in killed.drives:  # only whole drives are visible
        assert d.scans == 150 and len(killed) == 150 * len(killed.drives)
    splits = store_splits(store, DiregConfig().data.mining)  # training mines what is complete
    names = {p.source.drive for split in splits.values() for p in split[:50]}
    assert names <= {d.name for d in killed.drives}
    summary = _index([tmp_path / "bags"], store)
    assert summary.already == len(killed.drives) and len(ScanStore(store)) == 900
    assert not list((store / "drives").glob(".partial-*"))
    fresh = _index([tmp_path / "bags"], tmp_path / "fresh")
    for split, n in fresh.pairs.items():
        assert summary.pairs[split] == n


def test_store_and_memory_draw_the_same_pairs_and_first_step_loss(
    fleet: Path, tmp_path: Path
) -> None:
    from direg_core.training.trainer import Trainer

    _index([fleet], tmp_path / "store")
    cfg = DiregConfig()
    cfg.train.overlap_teacher = False
    cfg.data.source, cfg.data.paths = "bags", [str(fleet)]
    mem = training_pairs(cfg)
    cfg_s = DiregConfig()
    cfg_s.train.overlap_teacher = False
    cfg_s.data.source, cfg_s.data.paths = "store", [str(tmp_path / "store")]
    disk = training_pairs(cfg_s)
    assert isinstance(disk["train"], StorePairs) and len(mem["train"]) > 24
    for split in mem:
        assert [p.name for p in mem[split]] == [p.name for p in disk[split]]
    losses = []
    for c, splits in ((cfg, mem), (cfg_s, disk)):
        trainer = Trainer(c, splits["train"], splits["val"], tmp_path / c.data.source)
        losses.append(trainer._train_step().values["loss"])
    assert losses[0] == losses[1]


def test_store_pairs_pickle_as_their_path_and_remine_when_settings_change(
    fleet: Path, tmp_path: Path
) -> None:
    import pickle

    _index([fleet], tmp_path / "store")
    mining = DiregConfig().data.mining
    pairs = store_splits(tmp_path / "store", mining)["train"]
    blob = pickle.dumps(pairs)
    assert len(blob) < 1000
    back = pickle.loads(blob)
    assert len(back) == len(pairs) and back[3].name == pairs[3].name
    other = dataclasses.replace(mining, max_pairs_per_scan=1)
    assert not mined_for(ScanStore(tmp_path / "store"), other)
    fewer = store_splits(tmp_path / "store", other)["train"]
    assert 0 < len(fewer) < len(pairs)


def test_train_cli_takes_a_store(fleet: Path, tmp_path: Path) -> None:
    assert main(["index", str(fleet), "--out", str(tmp_path / "store")]) == 0
    argv = ["train", "--data", str(tmp_path / "store"), "--out", str(tmp_path / "run")]
    argv += ["--set", "train.max_steps=2", "--set", "train.overlap_teacher=false"]
    assert main(argv) == 0
    assert (tmp_path / "run" / "last.pt").is_file()
    assert main(["train", "--data", str(tmp_path / "nothing")]) == 2


# ---------------------------------------------------------------------------------------------
# Mining on arrays
# ---------------------------------------------------------------------------------------------
def _shuffled(t: ScanTable, order: np.ndarray) -> ScanTable:
    return ScanTable(
        t.drive_names, t.drive[order], t.index[order], t.stamp[order], t.xy[order], t.yaw[order],
        t.place[order],
    )  # fmt: skip


def test_mining_depends_neither_on_scan_order_nor_on_chunking(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    scans = [s for k in range(4) for s in road_scans(f"d{k}", 40, seed=k)]
    cfg = dataclasses.replace(DiregConfig().data.mining, within_drive_gaps=[1, 2])
    t = scan_table(scans)

    def named(table: ScanTable, ids: dict[str, np.ndarray]) -> dict[str, list[tuple[Any, ...]]]:
        key = [(table.drive_names[d], i) for d, i in zip(table.drive, table.index)]
        return {k: [(key[a], key[b]) for a, b in v.tolist()] for k, v in ids.items()}

    want = named(t, mine_ids(t, cfg))
    assert sum(len(v) for v in want.values()) > 100
    order = np.random.default_rng(0).permutation(len(t))
    assert named(_shuffled(t, order), mine_ids(_shuffled(t, order), cfg)) == want
    monkeypatch.setattr("direg_core.io.mining.CHUNK", 7)
    assert named(t, mine_ids(t, cfg)) == want
    assert CHUNK > 7
    per_source: dict[Any, int] = {}
    cross = [(a, b) for a, b in want["train"] + want["val"] + want["test"] if a[0] != b[0]]
    for a, _ in cross:
        per_source[a] = per_source.get(a, 0) + 1
    assert max(per_source.values()) <= cfg.max_pairs_per_scan
    assert len({frozenset(p) for p in cross}) == len(cross)
    assert {k: len(v) for k, v in mine_pairs(scans, cfg).items()} == {
        k: len(v) for k, v in want.items()
    }


def test_recordings_of_one_name_in_two_folders_are_two_drives(tmp_path: Path) -> None:
    for car in ("car1", "car2"):
        write_drive_bag(tmp_path / car / "drive_0", road_scans("drive_0", 4, seed=len(car)))
    summary = _index([tmp_path / "car1", tmp_path / "car2"], tmp_path / "store")
    names = [d.name for d in ScanStore(tmp_path / "store").drives]
    assert len(names) == 2 and "drive_0" in names and len(summary.reports) == 2
    again = _index([tmp_path / "car1", tmp_path / "car2"], tmp_path / "store")
    assert again.already == 2 and not again.reports
