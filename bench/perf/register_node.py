"""Benchmark register_node over real DDS: scans in at 13 Hz, poses out.

    python -m bench.perf.register_node [--duration 120 | --quick] [--checkpoint CKPT]
        [--bag BAG] [--reliable] [--json OUT.json]

Starts ``register_node`` as its own process (as ``ros2 run`` would), publishes PointCloud2 scans at
``--rate`` Hz (from ``--bag``, looped, or a synthetic ~300-point radar scan stream) and reports:
the median and p95 latency from publish to ``~/relative_pose`` received; the node's CPU use; its
memory (RSS) at start and end and its slope in MB per hour (RSS sampled every 10 s, least-squares
line; over a short run such as ``--quick`` the slope is the warm-up's, not a leak: judge leaks on
runs of ten minutes or more); the node's registration runtime per scan (p50 / p95 from its
diagnostics where it reports them, and from the last runtime sampled at each diagnostics
message); poses per scan (poses / (scans published - 1): the first scan is the first keyframe);
and scans dropped (published, but neither a pose nor a counted failure). Without
``--checkpoint`` an untrained model of the default config is used: same network, same cost.
Figures: printed, and as JSON in ``--json`` (default runs/bench/register_node.json).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import REPO, add_json_arg, median_p95, write_json

os.environ.setdefault("AMENT_PREFIX_PATH", str(REPO / ".venv"))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 200 + 20))

from direg_ros.evaluation import stop_process  # noqa: E402

RSS_SAMPLE_S = 10.0  # seconds between RSS samples of the node


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def proc_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def start_node(module: str, params: list[str], log: Path) -> subprocess.Popen:
    """``python -m MODULE --ros-args -p NAME:=VALUE ...`` (as ``ros2 run`` would), its output
    to ``log``."""
    args = [sys.executable, "-m", module, "--ros-args", *[a for p in params for a in ("-p", p)]]
    return subprocess.Popen(
        args,
        stdout=open(log, "w"),
        stderr=subprocess.STDOUT,
        cwd=REPO,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )


def spin_in_background(node: Any) -> Callable[[], None]:
    """Spin ``node`` on a daemon thread; returns the function that stops it."""
    import rclpy

    stop = threading.Event()
    spinner = threading.Thread(
        target=lambda: [rclpy.spin_once(node, timeout_sec=0.05) for _ in iter(stop.is_set, True)],
        daemon=True,
    )
    spinner.start()

    def halt() -> None:
        stop.set()
        spinner.join(timeout=5)

    return halt


def wait_until_up(
    ready: Callable[[], bool], proc: subprocess.Popen, what: str, log: Path, timeout: float
) -> None:
    """Wait for ``ready()`` (the node subscribed, its first diagnostics in), then 1 s more;
    exit naming the node's log if it dies or ``timeout`` passes."""
    deadline = time.monotonic() + timeout
    while not ready():
        if time.monotonic() > deadline or proc.poll() is not None:
            raise SystemExit(f"{what} did not come up; log: {log}")
        time.sleep(0.1)
    time.sleep(1.0)


class RssSampler(threading.Thread):
    """(seconds since start, RSS MB) of a process every ``period`` s until ``stop()``."""

    def __init__(self, pid: int, period: float = RSS_SAMPLE_S) -> None:
        super().__init__(daemon=True)
        self.pid, self.period = pid, period
        self.samples: list[tuple[float, float]] = []
        self._stop_event = threading.Event()
        self._t0 = time.monotonic()

    def sample(self) -> None:
        try:
            self.samples.append((time.monotonic() - self._t0, proc_rss_mb(self.pid)))
        except OSError:  # the process is gone
            pass

    def run(self) -> None:
        while not self._stop_event.wait(self.period):
            self.sample()

    def stop(self) -> None:
        self._stop_event.set()
        self.join(timeout=5)
        self.sample()  # the end of the run


def rss_slope_mb_per_h(samples: list[tuple[float, float]]) -> float:
    """Least-squares slope of RSS against time, MB per hour (NaN with fewer than 2 samples)."""
    pts = [(t, m) for t, m in samples if np.isfinite(m)]
    if len(pts) < 2 or pts[-1][0] - pts[0][0] <= 0:
        return float("nan")
    t, m = np.array(pts).T
    return float(np.polyfit(t / 3600.0, m, 1)[0])


def synthetic_stream(n: int, seed: int = 0):
    """Scans of a straight road lined with scatterers, a car at 15 m/s, ~13 Hz."""
    from direg_core.cloud import Scan
    from direg_core.transforms import apply, invert, se2

    rng = np.random.default_rng(seed)
    length = 15.0 / 13.0 * n + 200
    m = int(8 * length)  # 8 scatterers per metre of road: ~300 detections per scan
    xy = np.stack([rng.uniform(-50, length, m), rng.choice([-1, 1], m) * rng.uniform(4, 30, m)], 1)
    rcs = rng.uniform(-5, 25, len(xy)).astype(np.float32)
    for k in range(n):
        T = se2(15.0 / 13.0 * k, 0.0, 0.0)
        local = apply(invert(T), np.hstack([xy, np.zeros((len(xy), 1))]))
        r, az = np.hypot(local[:, 0], local[:, 1]), np.arctan2(local[:, 1], local[:, 0])
        keep = (r < 100) & (np.abs(az) < np.radians(60)) & (rng.random(len(xy)) < 0.5)
        yield Scan(
            points=local[keep]
            + np.hstack([rng.normal(0, 0.1, (keep.sum(), 2)), np.zeros((keep.sum(), 1))]),
            features=np.stack([rcs[keep], np.zeros(keep.sum(), np.float32)], 1),
            feature_names=("rcs", "v_r"),
            frame_id="radar",
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=120.0, help="seconds of scans (default 120)")
    ap.add_argument("--quick", action="store_true", help="20 s instead")
    ap.add_argument("--rate", type=float, default=13.0, help="scans per second (default 13)")
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--bag", type=Path, default=None, help="take the scans from this bag")
    ap.add_argument("--reliable", action="store_true", help="reliable QoS (default sensor data)")
    ap.add_argument(
        "--depth",
        type=int,
        default=None,
        help="register_node qos_depth (default: the node's default)",
    )
    ap.add_argument("--device", default="cpu")
    ap.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME:=VALUE",
        help="one more register_node parameter (repeatable), e.g. num_threads:=2",
    )
    add_json_arg(ap, "register_node")
    args = ap.parse_args(argv)
    duration = 20.0 if args.quick else args.duration
    n = int(duration * args.rate)

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    from direg_core.io.pointcloud2_encode import scan_to_pointcloud2
    from direg_ros.messages import diagnostic_values

    tmp = Path(tempfile.mkdtemp(prefix="bench_register_node_"))
    ckpt = args.checkpoint
    if ckpt is None:
        import torch

        from direg_core.config import DiregConfig
        from direg_core.model import build_model
        from direg_core.training.checkpoint import Checkpoint, save_checkpoint

        torch.manual_seed(0)
        state = build_model(DiregConfig()).state_dict()
        ckpt = save_checkpoint(
            tmp / "untrained.pt", Checkpoint(DiregConfig(), state, state, step=0)
        )
    if args.bag is not None:
        from direg_core.io.bags import read_scans

        base = read_scans(args.bag)
        scans = [base[k % len(base)] for k in range(n)]
    else:
        scans = list(synthetic_stream(n))
    # unique, increasing stamps (a looped bag reuses its scans: the stamp lives in the message)
    stamps = [int(1e18) + int(k * 1e9 / args.rate) for k in range(n)]
    msgs = [scan_to_pointcloud2(s, msg_cls="rclpy", stamp_ns=t) for s, t in zip(scans, stamps)]
    print(f"{n} scans, {np.mean([len(s) for s in scans]):.0f} points each on average", flush=True)

    qos_name = "reliable" if args.reliable else "sensor_data"
    params = [
        f"checkpoint:={ckpt}",
        f"qos_reliability:={qos_name}",
        f"device:={args.device}",
        "keyframe_distance_m:=0.0",
        *([f"qos_depth:={args.depth}"] if args.depth else []),
        *args.param,
    ]
    node_proc = start_node("direg_ros.register_node", params, tmp / "node.log")
    rclpy.init()
    node = rclpy.create_node("bench_register_node")
    sent: dict[int, float] = {}
    latency: list[float] = []
    diag: dict[str, str] = {}
    runtimes_s: list[float] = []  # the node's last registration runtime at each diagnostics message
    measuring = threading.Event()

    def on_pose(m: PoseWithCovarianceStamped) -> None:
        t = time.perf_counter()
        st = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
        if st in sent:
            latency.append(t - sent[st])

    def on_diag(m: DiagnosticArray) -> None:
        if m.status and "registration" in m.status[0].name:
            values = diagnostic_values(m)
            diag.update(values, message=m.status[0].message)
            if measuring.is_set() and int(float(values.get("registrations_ok", 0) or 0)) > 0:
                try:
                    runtimes_s.append(float(values["runtime_s"]))
                except (KeyError, ValueError):
                    pass

    node.create_subscription(
        PoseWithCovarianceStamped,
        "/register_node/relative_pose",
        on_pose,
        QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE),
    )
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 100)
    pub_qos = QoSProfile(
        depth=10,
        reliability=ReliabilityPolicy.RELIABLE
        if args.reliable
        else qos_profile_sensor_data.reliability,
    )
    pub = node.create_publisher(PointCloud2, "/points", pub_qos)
    halt = spin_in_background(node)
    try:
        up = lambda: pub.get_subscription_count() > 0 and bool(diag)  # noqa: E731
        wait_until_up(up, node_proc, "register_node", tmp / "node.log", 60)
        cpu0, rss0, wall0 = proc_cpu_s(node_proc.pid), proc_rss_mb(node_proc.pid), time.monotonic()
        rss = RssSampler(node_proc.pid)
        rss.sample()
        rss.start()
        measuring.set()
        period = 1.0 / args.rate
        t_next = time.perf_counter()
        for k, m in enumerate(msgs):
            t_next += period
            sent[stamps[k]] = time.perf_counter()
            pub.publish(m)
            time.sleep(max(0.0, t_next - time.perf_counter()))
        time.sleep(3.0)  # the last poses
        cpu1, rss1, wall1 = proc_cpu_s(node_proc.pid), proc_rss_mb(node_proc.pid), time.monotonic()
        rss.stop()
        time.sleep(1.2)  # one more diagnostics period
        measuring.clear()
    finally:
        halt()
        stop_process(node_proc, 15.0)
        node.destroy_node()
        rclpy.shutdown()
    failed = int(diag.get("registrations_failed", 0))
    received = int(diag.get("scans_received", 0))
    poses = len(latency)
    lat = np.array(latency) * 1e3 if latency else np.array([np.nan])

    def diag_ms(key: str) -> float | None:
        """A diagnostics runtime (s) in ms; None where the node does not report it."""
        try:
            return float(diag[key]) * 1e3
        except (KeyError, ValueError):
            return None

    sampled_p50, sampled_p95 = median_p95(runtimes_s)
    result = {
        "scans_published": n,
        "rate_hz": args.rate,
        "duration_s": duration,
        "qos": qos_name,
        "qos_depth": args.depth or "default",
        "scans_received_by_node": received,
        "poses": poses,
        "registrations_ok": int(diag.get("registrations_ok", 0)),
        "registrations_failed": failed,
        "inputs_rejected": int(diag.get("inputs_rejected", 0)),
        "last_diagnostic": diag.get("message", ""),
        # the first scan is the first keyframe: no pose for it by design
        "scans_dropped": n - 1 - poses - failed - int(diag.get("inputs_rejected", 0)),
        "latency_ms_median": float(np.median(lat)),
        "latency_ms_p95": float(np.percentile(lat, 95)),
        "latency_ms_max": float(lat.max()),
        "poses_per_scan": poses / max(n - 1, 1),
        "node_registration_runtime_ms_p50": diag_ms("runtime_p50_s"),
        "node_registration_runtime_ms_p95": diag_ms("runtime_p95_s"),
        # the last registration's runtime at each diagnostics message (~1 Hz) over the run
        "node_runtime_ms_sampled_p50": 1e3 * sampled_p50,
        "node_runtime_ms_sampled_p95": 1e3 * sampled_p95,
        "node_runtime_samples": len(runtimes_s),
        "node_cpu_percent": 100.0 * (cpu1 - cpu0) / (wall1 - wall0),
        "node_rss_mb_start": rss0,
        "node_rss_mb_end": rss1,
        "node_rss_mb_per_h": rss_slope_mb_per_h(rss.samples),
        "node_rss_samples": [[round(t, 1), round(m, 2)] for t, m in rss.samples],
        "model_version": diag.get("model_version", ""),
        "cpu_count": os.cpu_count(),
    }
    print(json.dumps({k: v for k, v in result.items() if k != "node_rss_samples"}, indent=2))
    write_json(args, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
