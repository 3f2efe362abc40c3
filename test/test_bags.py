"""Bag round trips on MCAP and sqlite3: stamps, points, features, interpolated sensor poses."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from direg_core.cloud import Scan
from direg_core.io.bag_writer import read_bag_metadata, write_drive_bag
from direg_core.io.bags import BagError, BagReader, find_bags, read_scans
from direg_core.io.poses import PoseTrack
from direg_core.transforms import se2

T0 = 1_700_000_000 * 10**9
PERIOD = 76_923_077  # 13 Hz radar
V, W = 8.0, 0.05  # m/s, rad/s: a constant-turn drive, which linear + slerp interpolate exactly
MOUNT = se2(3.6, -0.4, np.radians(2.0))
MOUNT[2, 3] = 0.5


def T_map_from_base(t_ns: int) -> np.ndarray:
    t = (t_ns - T0) / 1e9
    return se2(V * t, 2.0, W * t)


def make_scans(n: int, drive: str = "d0", seed: int = 0) -> list[Scan]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        stamp = T0 + 500_000_000 + i * PERIOD
        m = int(rng.integers(150, 400))
        pts = np.c_[rng.uniform(0, 150, (m, 2)), np.zeros(m)]
        out.append(
            Scan(
                points=pts,
                features=rng.normal(0, 5, (m, 2)).astype(np.float32),
                feature_names=("rcs", "v_r"),
                stamp_ns=stamp,
                frame_id="radar",
                T_map_from_sensor_gt=T_map_from_base(stamp) @ MOUNT @ se2(0.01, 0, 0),
                drive=drive,
                index=i,
            )
        )
    return out


@pytest.fixture(params=["mcap", "sqlite3"])
def storage(request: pytest.FixtureRequest) -> str:
    return request.param


def test_write_read_round_trip(tmp_path: Path, storage: str) -> None:
    scans = make_scans(25)
    coarse = [(T0 + k * 250_000_000, T_map_from_base(T0 + k * 250_000_000)) for k in range(12)]
    bag = write_drive_bag(
        tmp_path / "drive_a",
        iter(scans),
        coarse=coarse,
        T_base_from_radar=MOUNT,
        storage=storage,
        metadata={"seed": 3, "T": np.eye(2)},
    )
    assert read_bag_metadata(bag) == {"seed": 3, "T": [[1.0, 0.0], [0.0, 1.0]]}
    reader = BagReader(bag)
    topics = reader.topics()
    assert topics["/radar/points"].msgcount == 25 and topics["/gnss/odom"].msgcount == 12
    assert topics["/ground_truth/odom"].msgcount == 25 and "/tf_static" in topics
    assert len(reader) == 25
    back = list(reader)
    assert len(back) == 25
    # coarse samples end at T0 + 2.75 s: later scans have no coarse pose (no extrapolation)
    last_coarse = T0 + 11 * 250_000_000
    for s, b in zip(scans, back):
        assert b.stamp_ns == s.stamp_ns and b.frame_id == "radar"
        assert b.drive == "drive_a" and b.feature_names == ("rcs", "v_r")
        np.testing.assert_array_equal(b.points, s.points.astype(np.float32))
        np.testing.assert_array_equal(b.features, s.features)
        np.testing.assert_allclose(b.T_map_from_sensor_gt, s.T_map_from_sensor_gt, atol=1e-9)
        if s.stamp_ns <= last_coarse:
            np.testing.assert_allclose(
                b.T_map_from_sensor_coarse, T_map_from_base(s.stamp_ns) @ MOUNT, atol=1e-9
            )
        else:
            assert b.T_map_from_sensor_coarse is None
    assert [b.index for b in back] == list(range(25))


def test_gaps_are_not_bridged(tmp_path: Path) -> None:
    scans = make_scans(14)  # 0.5 s .. 1.5 s
    coarse = [(t, T_map_from_base(t)) for t in (T0, T0 + 900_000_000, T0 + 2_500_000_000)]
    bag = write_drive_bag(tmp_path / "gap", scans, coarse=coarse, T_base_from_radar=MOUNT)
    back = list(BagReader(bag, max_pose_gap_s=1.0))
    for b in back:
        inside = b.stamp_ns <= T0 + 900_000_000
        assert (b.T_map_from_sensor_coarse is not None) == inside
    assert all(b.T_map_from_sensor_coarse is not None for b in BagReader(bag, max_pose_gap_s=2.0))


def test_identity_mount_without_tf_static(tmp_path: Path) -> None:
    bag = write_drive_bag(
        tmp_path / "notf", make_scans(3), tf_static_topic="/not_tf", T_base_from_radar=MOUNT
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # absent topic: identity, silently
        back = list(BagReader(bag))
    # GT was written as base poses = sensor @ inv(mount); read with no mount it stays base poses
    s = make_scans(3)[1]
    np.testing.assert_allclose(
        back[1].T_map_from_sensor_gt, s.T_map_from_sensor_gt @ np.linalg.inv(MOUNT), atol=1e-9
    )


def test_many_bags_folder_and_bare_files(tmp_path: Path, storage: str) -> None:
    for k in range(2):
        write_drive_bag(tmp_path / "fleet" / f"car{k}", make_scans(4 + k, seed=k), storage=storage)
    bags = find_bags(tmp_path / "fleet")
    assert [b.name for b in bags] == ["car0", "car1"]
    scans = read_scans([tmp_path / "fleet"])
    assert [s.drive for s in scans] == ["car0"] * 4 + ["car1"] * 5
    assert BagReader(tmp_path / "fleet").topics()["/radar/points"].msgcount == 9
    bare = next((tmp_path / "fleet" / "car1").glob("car1.*"))
    assert len(list(BagReader(bare))) == 5


def test_errors_name_the_bag(tmp_path: Path) -> None:
    bag = write_drive_bag(tmp_path / "d", make_scans(2))
    with pytest.raises(
        BagError,
        match=r"bag .*d has no points topic '/lidar'; closest: '/radar/points'.*topics: /gr",
    ):
        len(BagReader(bag, points_topic="/lidar", strict=True))
    bad = tmp_path / "junk.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(BagError, match="junk.mcap"):
        list(BagReader(bad, strict=True))
    reader = BagReader(bad)  # a fleet read skips it and says why
    assert list(reader) == []
    assert reader.reports[str(bad)].status == "skipped"
    assert "junk.mcap" in reader.reports[str(bad)].reason
    with pytest.raises(BagError, match="does not exist"):
        BagReader(tmp_path / "missing")
    with pytest.raises(BagError, match="neither a bag"):
        (tmp_path / "empty").mkdir()
        BagReader(tmp_path / "empty")
    with pytest.raises(BagError, match="already exists"):
        write_drive_bag(bag, make_scans(1))


def test_writer_rejects_bad_streams_and_leaves_nothing(tmp_path: Path) -> None:
    scans = make_scans(3)
    with pytest.raises(BagError, match="stamp order"):
        write_drive_bag(tmp_path / "o", [scans[1], scans[0]])
    assert not (tmp_path / "o").exists()
    scans[0].frame_id = "lidar"
    with pytest.raises(BagError, match="frame 'lidar'"):
        write_drive_bag(tmp_path / "f", scans)
    with pytest.raises(BagError, match="no scans"):
        write_drive_bag(tmp_path / "e", [])


def test_slerp_matches_scipy() -> None:
    rng = np.random.default_rng(1)
    R = Rotation.random(6, random_state=2)
    stamps = np.cumsum(rng.integers(1, 10**8, 6))
    Ts = []
    for r in R.as_matrix():
        T = np.eye(4)
        T[:3, :3] = r
        T[:3, 3] = rng.normal(size=3)
        Ts.append(T)
    track = PoseTrack(zip(stamps.tolist(), Ts))
    ref = Slerp(stamps.astype(float), R)
    for t in rng.integers(stamps[0], stamps[-1], 20):
        T = track.at(int(t))
        np.testing.assert_allclose(T[:3, :3], ref([float(t)]).as_matrix()[0], atol=1e-9)
    assert track.at(int(stamps[0]) - 1) is None and track.at(int(stamps[-1]) + 1) is None
    np.testing.assert_allclose(track.at(int(stamps[2])), Ts[2], atol=1e-12)
