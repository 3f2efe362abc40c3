"""register_node over real DDS: poses out, and survival of malformed input with diagnostics that
say why. The node runs as its own process (``python -m direg_ros.register_node``)."""

from __future__ import annotations

import array
import copy
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from ros_support import (  # noqa: F401
    NodeProcess,
    RosHarness,
    landmark_world,
    ros,
    scan_msg,
    synthetic_scan,
    wait_until,
    write_untrained_checkpoint,
)

from direg_core.transforms import se2

pytestmark = pytest.mark.ros
NODE = "/register_node"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_untrained_checkpoint(tmp_path_factory.mktemp("ckpt") / "untrained.pt", step=1)


def _start(tmp_path: Path, checkpoint: Path, **params: Any) -> NodeProcess:
    base = {
        "checkpoint": str(checkpoint),
        "qos_reliability": "reliable",
        "qos_depth": 50,
        # An untrained model on a toy world: accept what it finds, the plumbing is tested here.
        "registrar.min_inlier_ratio": 0.0,
        "registrar.min_inliers": 0,
        "log_throttle_s": 0.0,
    }
    return NodeProcess("direg_ros.register_node", {**base, **params}, tmp_path / "node.log")


@pytest.fixture
def node(tmp_path: Path, checkpoint: Path) -> Iterator[NodeProcess]:
    proc = _start(tmp_path, checkpoint)
    yield proc
    proc.stop()


def _io(ros: RosHarness, topic: str = "/points") -> tuple[Any, list, list]:
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from sensor_msgs.msg import PointCloud2

    poses = ros.collect(PoseWithCovarianceStamped, f"{NODE}/relative_pose")
    diags = ros.collect(
        DiagnosticArray,
        "/diagnostics",
        transform=lambda m: m if m.status and "registration" in m.status[0].name else None,
    )
    pub = ros.publisher(PointCloud2, topic)
    wait_until(lambda: pub.get_subscription_count() > 0, 40, "register_node subscribing")
    ros.wait_publishers(f"{NODE}/relative_pose", "/diagnostics")
    return pub, poses, diags


def _diag_saying(diags: list, text: str, after: int) -> Any:
    wait_until(
        lambda: any(d is not None and text in d.status[0].message for d in diags[after:]),
        15,
        f"a diagnostic saying {text!r}",
    )
    return next(d for d in diags[after:] if d is not None and text in d.status[0].message)


def test_poses_odometry_and_diagnostics(ros: RosHarness, node: NodeProcess) -> None:
    from nav_msgs.msg import Odometry

    from direg_ros.messages import diagnostic_values, matrix_from_pose

    odom = ros.collect(Odometry, f"{NODE}/odometry")
    pub, poses, diags = _io(ros)
    ros.wait_publishers(f"{NODE}/odometry")
    world = landmark_world()
    truth = [se2(0.9 * k, 0.05 * k, 0.01 * k) for k in range(5)]
    stamps = [int((50 + 0.1 * k) * 1e9) for k in range(5)]
    for k in range(5):
        pub.publish(scan_msg(synthetic_scan(world, truth[k], stamps[k], seed=k)))
    wait_until(
        lambda: len(poses) >= 4 and len(odom) >= 5,
        30,
        lambda: f"4 poses and 5 odometry messages (got {len(poses)} and {len(odom)})",
    )
    got = [p.header.stamp.sec * 10**9 + p.header.stamp.nanosec for p in poses]
    assert got == stamps[1:], "each pose carries its scan's stamp"
    assert all(p.header.frame_id == "radar" for p in poses)
    cov = np.array(poses[0].pose.covariance).reshape(6, 6)
    assert np.all(np.linalg.eigvalsh(cov) > 0) and cov[0, 0] < 0.1
    T_last = matrix_from_pose(odom[-1].pose.pose)
    assert np.linalg.norm(T_last[:2, 3] - truth[-1][:2, 3]) < 0.5, "odometry chains the poses"
    assert odom[-1].header.frame_id == "odom" and odom[-1].child_frame_id == "base_link"
    assert odom[-1].twist.twist.linear.x > 5.0  # ~9 m/s
    wait_until(
        lambda: any(
            d is not None and diagnostic_values(d).get("registrations_ok") == "4" for d in diags
        ),
        10,
        "diagnostics counting 4 registrations",
    )
    d = diagnostic_values([d for d in diags if d is not None][-1])
    assert d["model_version"].startswith("direg-resunet") and float(d["runtime_s"]) > 0
    assert "inlier_ratio" in d and d["consecutive_failures"] == "0"


def _cloud(ros_scan_msg: Any, **changes: Any) -> Any:
    msg = copy.deepcopy(ros_scan_msg)
    for k, v in changes.items():
        if k == "frame_id":
            msg.header.frame_id = v
        elif k == "stamp_s":
            msg.header.stamp.sec, msg.header.stamp.nanosec = int(v), 0
        else:
            setattr(msg, k, v)
    return msg


def test_survives_malformed_clouds_and_says_why(ros: RosHarness, node: NodeProcess) -> None:
    from sensor_msgs.msg import PointField

    from direg_core.cloud import Scan
    from direg_ros.messages import diagnostic_values

    pub, poses, diags = _io(ros)
    world = landmark_world()
    good = [
        scan_msg(synthetic_scan(world, se2(0.8 * k, 0, 0), int((10 + k) * 1e9), seed=k))
        for k in range(4)
    ]
    pub.publish(good[0])
    pub.publish(good[1])
    wait_until(lambda: len(poses) == 1, 20, "the first pose")
    nan_scan = synthetic_scan(world, se2(1.6, 0, 0), int(12e9))
    nan_scan.points[:] = np.nan
    xyz_only = Scan(points=nan_scan.points * 0 + 1.0, frame_id="radar", stamp_ns=int(12e9))
    bad_field = _cloud(good[2])
    bad_field.fields = list(bad_field.fields) + [
        PointField(name="snr", offset=400, datatype=7, count=1)
    ]
    cases = [
        (_cloud(good[2], data=array.array("B", bytes(good[2].data)[:-7])), "data"),
        (_cloud(good[2], width=0, row_step=0, data=array.array("B")), "empty"),
        (scan_msg(nan_scan), "no finite points"),
        (scan_msg(xyz_only), "rcs"),
        (bad_field, "snr"),
        (_cloud(good[2], frame_id="lidar"), "frame_id 'lidar'"),
        (_cloud(good[2], frame_id=""), "empty header.frame_id"),
        (_cloud(good[2], stamp_s=3), "stamps went backwards"),
    ]
    for msg, why in cases:
        n = len(diags)
        pub.publish(msg)
        d = _diag_saying(diags, why, n)
        assert d.status[0].level == b"\x01", f"{why}: expected WARN"
        assert node.alive(), f"register_node died on: {why}\n{node.text()[-3000:]}"
    # Still registering: the scan after the backwards stamp became the keyframe.
    n_poses = len(poses)
    pub.publish(_cloud(good[3], stamp_s=4))
    wait_until(lambda: len(poses) > n_poses, 20, "a pose after the bad clouds")
    wait_until(
        lambda: any(
            d is not None and int(diagnostic_values(d)["inputs_rejected"]) >= 7 for d in diags
        ),
        10,
        "7 rejected inputs counted",
    )
    assert node.alive()


def test_synced_pairs_by_stamp(ros: RosHarness, tmp_path: Path, checkpoint: Path) -> None:
    from sensor_msgs.msg import PointCloud2

    from direg_ros.messages import matrix_from_pose

    proc = _start(tmp_path, checkpoint, pairing="synced", sync_slop_s=0.02)
    try:
        pub_t, poses, _ = _io(ros, "/points_target")
        pub_s = ros.publisher(PointCloud2, "/points_source")
        wait_until(lambda: pub_s.get_subscription_count() > 0, 20, "points_source subscription")
        world = landmark_world()
        for k in range(3):
            t = int((20 + k) * 1e9)
            pub_s.publish(scan_msg(synthetic_scan(world, se2(10 * k, 0, 0), t, seed=k)))
            # target 10 ms later (within the slop), 1.5 m ahead: its pose in the source frame
            pub_t.publish(
                scan_msg(synthetic_scan(world, se2(10 * k + 1.5, 0, 0.02), t + 10**7, seed=10 + k))
            )
        # unmatched: 50 ms apart, beyond the slop
        pub_s.publish(scan_msg(synthetic_scan(world, se2(40, 0, 0), int(30e9), seed=5)))
        pub_t.publish(scan_msg(synthetic_scan(world, se2(40, 0, 0), int(30.05e9), seed=6)))
        wait_until(lambda: len(poses) >= 3, 30, "3 synced poses")
        assert [p.header.stamp.sec for p in poses] == [20, 21, 22]
        assert all(p.header.stamp.nanosec == 10**7 for p in poses), (
            "stamped with the target's stamp"
        )
        for p in poses:
            T = matrix_from_pose(p.pose.pose)
            assert abs(T[0, 3] - 1.5) < 0.3, "the target's pose in the source frame"
        import time

        time.sleep(1.0)
        assert len(poses) == 3
    finally:
        proc.stop()


def _guess_node(ros: RosHarness, tmp_path: Path, checkpoint: Path, wait_s: float, **params):
    """A node taking initial guesses, a keyframe at every scan: (process, scan publisher, poses
    received, initial-guess publisher, once the node listens to it)."""
    from nav_msgs.msg import Odometry

    proc = _start(
        tmp_path,
        checkpoint,
        use_initial_guess=True,
        initial_guess_wait_s=wait_s,
        keyframe_distance_m=0.0,
        keyframe_angle_deg=0.0,
        sensor_frame="radar",
        **params,
    )
    try:
        pub, poses, _ = _io(ros)
        odom = ros.publisher(Odometry, "/initial_guess")
        wait_until(lambda: odom.get_subscription_count() > 0, 20, "initial_guess subscription")
    except BaseException:
        proc.stop()
        raise
    return proc, pub, poses, odom


def test_a_scan_waits_for_the_initial_guess_at_its_stamp(
    ros: RosHarness, tmp_path: Path, checkpoint: Path
) -> None:
    """Each guess comes 0.3 s after its scan, as two topics of one recording may race: the scan
    waits for it (``initial_guess_wait_s``) instead of taking the guess one scan period stale."""
    import time

    from direg_ros.messages import matrix_from_pose, odometry_msg

    # a correction of at most 0.5 m: only the guess at the scan's own stamp (the truth here)
    # leads to a pose within 0.5 m; with the guesses one scan stale the prior is the step
    # before's motion, 1.5-2 m off (the steps vary)
    gate = {"ransac.max_correction_m": 0.5, "ransac.max_correction_deg": 2.0}
    proc, pub, poses, odom = _guess_node(ros, tmp_path, checkpoint, 1.0, **gate)
    try:
        world = landmark_world()
        xs = [0.0, 2.0, 2.5, 5.0]
        stamps = [int((60 + 0.1 * k) * 1e9) for k in range(len(xs))]
        # the guess stream runs before the first scan, as a GNSS receiver's does (an empty
        # buffer awaits nothing); several messages, as a fresh DDS match may miss the first
        for k in range(5, 0, -1):
            odom.publish(
                odometry_msg(
                    se2(-2.0 * k, 0.0, 0.0),
                    np.zeros(6),
                    np.eye(6),
                    np.eye(6),
                    stamps[0] - k * 10**8,
                    "map",
                    "radar",
                )
            )
            time.sleep(0.1)
        time.sleep(0.3)
        for x, t in zip(xs, stamps):
            pub.publish(scan_msg(synthetic_scan(world, se2(x, 0.0, 0.0), t, seed=t % 97)))
            time.sleep(0.3)  # the node is idle when each scan comes: it would not wait by chance
            odom.publish(
                odometry_msg(se2(x, 0.0, 0.0), np.zeros(6), np.eye(6), np.eye(6), t, "map", "radar")
            )
            time.sleep(1.0)
        wait_until(lambda: len(poses) >= 3, 30, "3 poses")
        step = {t: x1 - x0 for x0, x1, t in zip(xs, xs[1:], stamps[1:])}
        for p in poses:
            stamp = p.header.stamp.sec * 10**9 + p.header.stamp.nanosec
            dx = matrix_from_pose(p.pose.pose)[0, 3] - step[stamp]
            assert abs(dx) < 0.5, f"pose x {dx:+.2f} m off the truth: a stale guess was used"
        assert "registering without prior" not in proc.text()
    finally:
        proc.stop()


def test_a_scan_whose_guess_never_comes_goes_on_after_its_wait(
    ros: RosHarness, tmp_path: Path, checkpoint: Path
) -> None:
    """The guess stream stops just before the scans (a dropped GNSS message): each scan waits
    ``initial_guess_wait_s`` in the node's queue, then is registered all the same; the node keeps
    taking scans meanwhile (no callback blocks)."""
    import time

    from direg_ros.messages import odometry_msg

    proc, pub, poses, odom = _guess_node(ros, tmp_path, checkpoint, 0.3)
    try:
        world = landmark_world()
        xs = [0.0, 0.5, 1.0, 1.5]
        stamps = [int((60 + 0.1 * k) * 1e9) for k in range(len(xs))]
        for k in range(5, 0, -1):  # guesses up to just before the first scan, then none
            T = se2(-0.5 * k, 0.0, 0.0)
            odom.publish(
                odometry_msg(
                    T, np.zeros(6), np.eye(6), np.eye(6), stamps[0] - k * 10**7, "map", "radar"
                )
            )
            time.sleep(0.1)
        time.sleep(0.3)
        for x, t in zip(xs, stamps):
            pub.publish(scan_msg(synthetic_scan(world, se2(x, 0.0, 0.0), t, seed=t % 97)))
            time.sleep(0.05)
        wait_until(lambda: len(poses) >= 3, 30, "3 poses without a guess at their stamps")
        assert proc.alive()
    finally:
        proc.stop()


def test_only_checkpoint_set_registers_with_the_checkpoints_settings(
    ros: RosHarness, tmp_path: Path
) -> None:
    """`register_node -p checkpoint:=MODEL` alone: the checkpoint's gates decide (the node's own
    defaults once overrode them and refused most radar poses). A checkpoint whose config demands
    10^6 inliers gets every pose refused by that gate, named; the same model with
    ``-p registrar.min_inliers:=0`` publishes poses."""
    from direg_core.config import DiregConfig
    from direg_ros.messages import diagnostic_values

    cfg = DiregConfig()
    cfg.registrar.min_inliers = 1_000_000
    strict = write_untrained_checkpoint(tmp_path / "strict.pt", step=1, cfg=cfg)
    world = landmark_world()
    for name, params in (("checkpoint only", {}), ("override", {"registrar.min_inliers": 0})):
        node = NodeProcess(
            "direg_ros.register_node",
            {"checkpoint": str(strict), "qos_reliability": "reliable", "qos_depth": 50, **params},
            tmp_path / f"{name.replace(' ', '_')}.log",
        )
        try:
            pub, poses, diags = _io(ros)
            start = len(diags)
            for k in range(4):
                pub.publish(
                    scan_msg(
                        synthetic_scan(
                            world, se2(0.9 * k, 0.0, 0.0), int((70 + 0.1 * k) * 1e9), seed=k
                        )
                    )
                )

            def handled(diags: list = diags, start: int = start) -> bool:
                values = [diagnostic_values(d) for d in diags[start:] if d is not None]
                return any(
                    int(v.get("registrations_ok", 0)) + int(v.get("registrations_failed", 0)) >= 3
                    for v in values
                )

            wait_until(handled, 30, f"{name}: 3 scans registered or refused")
            if name == "checkpoint only":
                assert not poses
                assert "registrar.min_inliers 1000000" in node.text()
            else:
                wait_until(lambda poses=poses: len(poses) >= 3, 15, "3 poses")
            poses.clear()
        finally:
            node.stop()
