"""Evaluation through the ROS 2 graph: `direg play` a recorded drive into register_node (both as
their own processes, over real DDS) and score the relative poses it publishes against GT.

Used by ``direg demo --ros``; the same numbers as ``direg eval`` but through the node's pairing,
gating and message conversion.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np

from direg_core.cloud import Scan
from direg_core.config import DataConfig, DiregConfig, EvalConfig
from direg_core.evaluation.evaluate import ODOMETRY_PARAMETERS
from direg_core.evaluation.metrics import rre_deg, rte, success_of_errors
from direg_core.io.bags import BagReader, read_scans
from direg_core.presets import shipped_file
from direg_core.transforms import invert, yaw_of


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> int | None:
    """Stop a node process as ``ros2 launch`` does: SIGINT, then SIGKILL after ``timeout`` s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


def ros_param_args(params: dict[str, Any]) -> list[str]:
    """``--ros-args`` ``-p name:=value`` pairs for Python values (bools, numbers, strings,
    lists)."""
    out: list[str] = []
    for k, v in params.items():
        out += ["-p", f"{k}:={_ros_value(v)}"]
    return out


def _ros_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):  # YAML flow list; strings quoted (they may hold brackets)
        return (
            "[" + ",".join(json.dumps(x) if isinstance(x, str) else _ros_value(x) for x in v) + "]"
        )
    if isinstance(v, str):
        return v if v else "''"
    return repr(v)


def replay_node_params(
    checkpoint: str | Path, bag: Path, data: DataConfig, sensor_frame: str = "radar"
) -> dict[str, Any]:
    """The bag-specific register_node parameters of a replay scored on consecutive scans (the
    recipe itself: ``--params-file`` ``odometry_parameters_file()``): the checkpoint, reliable QoS
    for a replay, and the radar mount (base_link <- sensor_frame) from the bag's /tf_static."""
    static = BagReader.from_config(data, paths=[bag]).read_poses(bag).static
    mount = static.lookup("base_link", sensor_frame)
    mount = np.eye(4) if mount is None else mount
    return {
        "checkpoint": str(checkpoint),
        "qos_reliability": "reliable",
        "qos_depth": 1000,
        "base_from_sensor": [
            float(mount[0, 3]),
            float(mount[1, 3]),
            float(mount[2, 3]),
            0.0,
            0.0,
            yaw_of(mount),
        ],
    }


def odometry_parameters_file() -> Path:
    """``config/register_node_odometry.yaml`` as shipped (checkout or install)."""
    return shipped_file(ODOMETRY_PARAMETERS)


def evaluate_through_ros(
    checkpoint: Path,
    data_dir: Path,
    cfg: DiregConfig,
    drive: str | None = None,
    rate: float = 2.0,
    timeout_s: float = 900.0,
) -> dict[str, float]:
    """RR / RTE / RRE of register_node (consecutive scans, GNSS initial guess) on one drive."""
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from direg_ros.messages import matrix_from_pose

    bags = sorted(p.parent for p in Path(data_dir).glob("*/metadata.yaml"))
    bag = next((b for b in bags if b.name == drive), bags[-1]) if drive else bags[-1]
    scans = read_scans([bag], cfg.data)
    domain = os.getpid() % 100 + 120
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED="1")
    args = [
        sys.executable,
        "-m",
        "direg_ros.register_node",
        "--ros-args",
        "-r",
        "points:=/radar/points",
        "-r",
        "initial_guess:=/gnss/odom",
        "--params-file",
        str(odometry_parameters_file()),
        *ros_param_args(
            replay_node_params(checkpoint, bag, cfg.data, scans[0].frame_id or "radar")
        ),
    ]
    log = open(Path(data_dir).parent / "register_node.log", "w")
    node = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    listener = rclpy.create_node("direg_demo_listener", context=ctx)
    poses: dict[int, np.ndarray] = {}
    listener.create_subscription(
        PoseWithCovarianceStamped,
        "/register_node/relative_pose",
        lambda m: poses.__setitem__(
            m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, matrix_from_pose(m.pose.pose)
        ),
        QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE),
    )
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(listener)
    stop = threading.Event()

    def _spin() -> None:
        while not stop.is_set():
            executor.spin_once(timeout_sec=0.05)

    spin = threading.Thread(target=_spin, daemon=True)
    spin.start()
    t0 = time.monotonic()
    try:
        subprocess.run(
            [
                sys.executable,
                "-m",
                "direg_core.cli",
                "play",
                str(bag),
                "--rate",
                str(rate),
                "--wait-for",
                "/radar/points",
                "/gnss/odom",
            ],
            env=env,
            check=True,
            timeout=timeout_s,
        )
        # the node may still be working through its queue
        last, idle = len(poses), time.monotonic()
        while time.monotonic() - idle < 10.0 and node.poll() is None:
            time.sleep(0.5)
            if len(poses) != last:
                last, idle = len(poses), time.monotonic()
    finally:
        stop.set()
        spin.join(timeout=5)
        stop_process(node, 10.0)
        log.close()
        listener.destroy_node()
        rclpy.shutdown(context=ctx)
    return {
        **score_consecutive(scans, poses, cfg.eval),
        "poses": float(len(poses)),
        "wall_s": time.monotonic() - t0,
    }


def score_consecutive(
    scans: Sequence[Scan], poses_by_stamp: dict[int, np.ndarray], cfg: EvalConfig
) -> dict[str, float]:
    """RR over consecutive scans (a missing pose counts as a failure), mean RTE / RRE over the
    successes, medians over every pose received; each pose is ``T_previous_from_scan`` stamped
    with the scan's stamp, as register_node publishes it with a keyframe every scan."""
    hits, ok_t, ok_r, all_t, all_r = 0, [], [], [], []
    for prev, cur in zip(scans[:-1], scans[1:]):
        T = poses_by_stamp.get(cur.stamp_ns)
        if T is None:
            continue
        # scored scans carry GT (the caller's contract; a scan without it fails here as before)
        T_gt = invert(cast(np.ndarray, prev.T_map_from_sensor_gt)) @ cur.T_map_from_sensor_gt
        e_t, e_r = rte(T, T_gt), rre_deg(T, T_gt)
        all_t.append(e_t)
        all_r.append(e_r)
        if success_of_errors(e_t, e_r, cfg):
            hits += 1
            ok_t.append(e_t)
            ok_r.append(e_r)
    nan = float("nan")
    return {
        "RR": hits / max(1, len(scans) - 1),
        "RTE": float(np.mean(ok_t)) if ok_t else nan,
        "RRE": float(np.mean(ok_r)) if ok_r else nan,
        "RTE_median": float(np.median(all_t)) if all_t else nan,
        "RRE_median": float(np.median(all_r)) if all_r else nan,
        "n": float(len(scans) - 1),
    }
