"""`direg play` over real DDS: topics in stamp order, at a rate factor, /clock, waiting for
subscribers, every message delivered with reliable QoS."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from ros_support import REPO, RosHarness, ros, wait_until, write_synthetic_drive_bags  # noqa: F401

pytestmark = pytest.mark.ros


def _stamp(m) -> int:
    return m.header.stamp.sec * 10**9 + m.header.stamp.nanosec


def test_play_publishes_in_order_at_rate_with_clock(ros: RosHarness, tmp_path: Path) -> None:
    from nav_msgs.msg import Odometry
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import PointCloud2

    from direg_core.io.pointcloud2 import pointcloud2_to_scan

    bags = write_synthetic_drive_bags(tmp_path / "bags", drives=2, scans=10, rate_hz=10.0)
    arrivals: list[tuple[str, float, int]] = []
    ros.collect(
        PointCloud2,
        "/radar/points",
        transform=lambda m: arrivals.append(("points", time.monotonic(), _stamp(m))),
    )
    odom = ros.collect(Odometry, "/coarse", transform=_stamp)
    clock = ros.collect(Clock, "/clock", transform=lambda m: m.clock.sec * 10**9 + m.clock.nanosec)
    clouds = ros.collect(PointCloud2, "/radar/points", transform=pointcloud2_to_scan)
    # Started before anything subscribes to the remapped odometry: it must wait for it.
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "direg_core.cli",
            "play",
            *map(str, bags),
            "--rate",
            "2",
            "--clock",
            "--remap",
            "/gnss/odom:=/coarse",
            "--wait-for",
            "/radar/points",
            "/coarse",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, out
    wait_until(lambda: len(clouds) == 20 and len(odom) == 20, 10, "every message (reliable)")
    stamps = [s for _, _, s in arrivals]
    per_bag = [stamps[:10], stamps[10:]]
    assert all(b == sorted(b) for b in per_bag), "stamp order within each bag"
    assert per_bag[0][0] < per_bag[1][0], "bags one after the other"
    # 0.9 s of recording per bag at rate 2: ~0.45 s of wall time each
    walls = [arrivals[9][1] - arrivals[0][1], arrivals[19][1] - arrivals[10][1]]
    assert all(0.3 < w < 1.2 for w in walls), walls
    assert len(clock) >= 20 and clock[: len(clock) // 2] == sorted(clock[: len(clock) // 2])
    assert clouds[0].feature_names == ("rcs", "v_r") and len(clouds[0]) > 10
    assert "tf2_msgs/msg/TFMessage is not installed" in out or "/tf_static" in out


def test_play_reports_bad_input(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "direg_ros.play", str(tmp_path / "nope")],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert out.returncode == 2 and "not found" in out.stderr
