"""Benchmark trainer_node live over real DDS: what a 13 Hz scan stream costs the node, and the
training speed it keeps.

    python -m bench.perf.trainer_node [--duration 90 | --quick] [--rate 13] [--json OUT.json]

Starts ``trainer_node`` in live mode as its own process with its defaults (as ``ros2 run`` would)
and publishes a synthetic ~300-point radar stream with its coarse poses (nav_msgs/Odometry on
``initial_guess``) at ``--rate`` Hz. Two phases:
1. ``--idle-s`` seconds of scans without poses: the node buffers them but cannot mine pairs, so its
   CPU is what taking the stream costs (message handling and the executor's wait loop);
2. scans with poses for the rest: the node mines pairs and trains; the figure is the training
   steps per second over the phase (steps counted from its diagnostics) and the node's CPU.
CPU is reported for the whole process and for its main thread (where rclpy's executor spins).
Figures: printed, and as JSON in ``--json`` (default runs/bench/trainer_node.json).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from bench.common import add_json_arg, write_json
from bench.perf.register_node import (
    proc_cpu_s,
    spin_in_background,
    start_node,
    synthetic_stream,
    wait_until_up,
)
from direg_ros.evaluation import stop_process


def thread_cpu_s(pid: int, tid: int) -> float:
    """User + system CPU seconds of one thread of a process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=90.0, help="seconds of scans (default 90)")
    ap.add_argument("--quick", action="store_true", help="40 s instead")
    ap.add_argument("--idle-s", type=float, default=15.0, help="phase 1 length (default 15)")
    ap.add_argument("--rate", type=float, default=13.0, help="scans per second (default 13)")
    add_json_arg(ap, "trainer_node")
    args = ap.parse_args(argv)
    duration = 40.0 if args.quick else args.duration
    n = int(duration * args.rate)
    n_idle = int(min(args.idle_s, duration / 2) * args.rate)

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    from direg_core.io.pointcloud2_encode import scan_to_pointcloud2
    from direg_core.transforms import se2
    from direg_ros.messages import diagnostic_values, odometry_msg

    scans = list(synthetic_stream(n))
    stamps = [int(1e18) + int(k * 1e9 / args.rate) for k in range(n)]
    clouds = [scan_to_pointcloud2(s, msg_cls="rclpy", stamp_ns=t) for s, t in zip(scans, stamps)]
    zeros = [0.0] * 36
    guesses = [  # the stream's car drives 15 m/s along x (synthetic_stream)
        odometry_msg(se2(15.0 / 13.0 * k, 0, 0), [0.0] * 6, zeros, zeros, t, "map", "radar")
        for k, t in enumerate(stamps)
    ]
    tmp = Path(tempfile.mkdtemp(prefix="bench_trainer_node_"))
    params = ["mode:=live", f"out_dir:={tmp / 'out'}"]
    node_proc = start_node("direg_ros.trainer_node", params, tmp / "node.log")
    rclpy.init()
    node = rclpy.create_node("bench_trainer_node")
    diag: list[tuple[float, dict[str, str]]] = []

    def on_diag(m: DiagnosticArray) -> None:
        if m.status and "training" in m.status[0].name:
            diag.append((time.monotonic(), diagnostic_values(m)))

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 100)
    pub = node.create_publisher(PointCloud2, "/points", qos_profile_sensor_data)
    pub_guess = node.create_publisher(Odometry, "/initial_guess", qos_profile_sensor_data)
    halt = spin_in_background(node)
    pid = node_proc.pid
    marks: list[tuple[float, float, float]] = []  # (monotonic, process CPU s, main thread CPU s)

    def mark() -> None:
        marks.append((time.monotonic(), proc_cpu_s(pid), thread_cpu_s(pid, pid)))

    try:
        up = lambda: pub.get_subscription_count() > 0 and bool(diag)  # noqa: E731
        wait_until_up(up, node_proc, "trainer_node", tmp / "node.log", 90)
        period, t_next = 1.0 / args.rate, time.perf_counter()
        for k in range(n):
            if k in (n_idle // 4, n_idle):  # phase 1 measured after its first quarter
                mark()
            if k == n_idle + (n - n_idle) // 3:  # phase 2 measured once training runs
                mark()
            if k >= n_idle:
                pub_guess.publish(guesses[k])
            pub.publish(clouds[k])
            t_next += period
            time.sleep(max(0.0, t_next - time.perf_counter()))
        mark()
    finally:
        halt()
        stop_process(node_proc, 30.0)
        node.destroy_node()
        rclpy.shutdown()

    def pct(a: int, b: int, i: int) -> float:
        return round(100 * (marks[b][i] - marks[a][i]) / (marks[b][0] - marks[a][0]), 1)

    def step_at(t: float) -> int:
        before = [int(d.get("step", 0) or 0) for s, d in diag if s <= t]
        return before[-1] if before else 0

    t2, t3 = marks[2][0], marks[3][0]
    last = diag[-1][1] if diag else {}
    result = {
        "rate_hz": args.rate,
        "duration_s": duration,
        "scans_published": n,
        "scans_received_by_node": int(last.get("scans_received", 0) or 0),
        "stream_only_node_cpu_percent": pct(0, 1, 1),
        "stream_only_main_thread_cpu_percent": pct(0, 1, 2),
        "training_node_cpu_percent": pct(2, 3, 1),
        "training_main_thread_cpu_percent": pct(2, 3, 2),
        "training_steps_per_s": round((step_at(t3) - step_at(t2)) / (t3 - t2), 3),
        "training_steps_measured": step_at(t3) - step_at(t2),
        "state_at_end": last.get("state", ""),
        "node_log": str(tmp / "node.log"),
    }
    for k, v in result.items():
        print(f"{k}: {v}")
    write_json(args, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
