"""Helpers of the test_ros_* files: a private DDS domain, a spinning test node, node processes,
synthetic radar scans and small checkpoints. Real rclpy and DDS; nothing is mocked.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
VENV = REPO / ".venv"

# What scripts/env.sh sets, for a pytest started without it.
if VENV.is_dir():
    os.environ.setdefault("AMENT_PREFIX_PATH", str(VENV))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
# One DDS domain per test process keeps concurrent test runs on this machine apart.
DOMAIN_ID = os.getpid() % 200 + 20
os.environ["ROS_DOMAIN_ID"] = str(DOMAIN_ID)

from direg_ros.evaluation import ros_param_args, stop_process  # noqa: E402


@pytest.fixture
def ros_domain() -> int:
    """This test process's ROS_DOMAIN_ID."""
    return DOMAIN_ID


def wait_until(
    predicate: Callable[[], bool],
    timeout: float,
    what: str | Callable[[], str] = "condition",
    poll: float = 0.02,
) -> None:
    """Poll ``predicate`` until true; fail the test naming ``what`` after ``timeout`` s. A callable
    ``what`` is called at the failure, so it can say how far the wait got (counts received)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(poll)
    said = what() if callable(what) else what
    raise AssertionError(f"timed out after {timeout} s waiting for {said}")


class RosHarness:
    """A test-side rclpy node in its own context, spun on a background thread."""

    def __init__(self, name: str = "direg_test") -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=DOMAIN_ID)
        self.node = rclpy.create_node(name, context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.subscriptions: dict[str, Any] = {}
        self.clients: dict[str, Any] = {}
        self._stop = False
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop and self.ctx.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # shutting down
                if self._stop:
                    return
                raise

    def collect(
        self,
        msg_type: Any,
        topic: str,
        qos: Any = None,
        transform: Callable[[Any], Any] | None = None,
    ) -> list[Any]:
        """Subscribe and append every message (or ``transform(msg)``) to the returned list."""
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        out: list[Any] = []
        qos = qos or QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.subscriptions[topic] = self.node.create_subscription(
            msg_type, topic, lambda m: out.append(transform(m) if transform else m), qos
        )
        return out

    def wait_publishers(self, *topics: str, timeout: float = 40.0) -> None:
        """Wait until each collected topic is matched with a publisher (no message lost)."""
        for t in topics:
            sub = self.subscriptions[t]
            wait_until(lambda s=sub: s.get_publisher_count() > 0, timeout, f"a publisher on {t}")

    def publisher(
        self,
        msg_type: Any,
        topic: str,
        reliable: bool = True,
        depth: int = 1000,
        latched: bool = False,
    ) -> Any:
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        qos = QoSProfile(
            depth=depth,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        )
        if latched:
            qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
        return self.node.create_publisher(msg_type, topic, qos)

    def client(self, srv_type: Any, name: str) -> Any:
        """A client of service ``name``, made once and matched with the server (so that a call
        timed after this times the server, not discovery)."""
        if name not in self.clients:
            self.clients[name] = self.node.create_client(srv_type, name)
        client = self.clients[name]
        wait_until(lambda: client.service_is_ready(), 20.0, f"service {name}")
        return client

    def call(self, srv_type: Any, name: str, timeout: float = 60.0, resend_s: float = 10.0) -> Any:
        """Call an idempotent service (the nodes' Trigger services) and return its reply. The
        request is sent again every ``resend_s`` without a reply: Fast DDS drops a reply when it
        has not matched the client's response reader within 100 ms of the request (a discovery
        race of new clients under load, ros2/rmw_fastrtps#390 and #467)."""
        client = self.client(srv_type, name)
        sent: list[Any] = []
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            sent.append(client.call_async(srv_type.Request()))
            until = min(deadline, time.monotonic() + resend_s)
            while time.monotonic() < until and not any(f.done() for f in sent):
                time.sleep(0.02)
            done = [f for f in sent if f.done()]
            if done:
                return done[0].result()
        raise AssertionError(
            f"timed out after {timeout} s waiting for reply of {name} ({len(sent)} requests sent)"
        )

    def trainer_outputs(self, node: str = "/trainer_node") -> tuple[list[str], list[Any]]:
        """(checkpoint paths published on ``NODE/checkpoint`` (transient local), the values of
        each training status in /diagnostics), both filled as they arrive."""
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import String

        from direg_ros.messages import diagnostic_values
        from direg_ros.qos import latched_qos

        ckpts = self.collect(
            String, f"{node}/checkpoint", latched_qos(), transform=lambda m: m.data
        )
        diags = self.collect(
            DiagnosticArray,
            "/diagnostics",
            transform=lambda m: (
                diagnostic_values(m) if m.status and "training" in m.status[0].name else None
            ),
        )
        return ckpts, diags

    def close(self) -> None:
        import rclpy

        self._stop = True
        self._thread.join(timeout=5)
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


@pytest.fixture
def ros() -> Iterator[RosHarness]:
    """A spinning test node on this process's domain."""
    h = RosHarness()
    yield h
    h.close()


class NodeProcess:
    """A node started as its own process (``python -m MODULE --ros-args ...``), log to a file."""

    def __init__(
        self,
        module: str,
        params: dict[str, Any],
        log: Path,
        remaps: Sequence[str] = (),
        name: str | None = None,
        params_file: Path | None = None,
    ) -> None:
        args = [sys.executable, "-m", module, "--ros-args"]
        if params_file is not None:  # first: the -p values below win over the file
            args += ["--params-file", str(params_file)]
        args += ros_param_args(params)
        for r in remaps:
            args += ["-r", r]
        if name:
            args += ["-r", f"__node:={name}"]
        self.log = log
        self._log_file = open(log, "w")
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
        self.proc = subprocess.Popen(
            args, stdout=self._log_file, stderr=subprocess.STDOUT, env=env, cwd=REPO
        )

    def alive(self) -> bool:
        return self.proc.poll() is None

    def text(self) -> str:
        if not self._log_file.closed:
            self._log_file.flush()
        return self.log.read_text()

    def tail(self, lines: int = 40) -> str:
        """The last ``lines`` lines of the node's log (attached to a failed test's report)."""
        return "\n".join(self.text().splitlines()[-lines:])

    def stop(self, timeout: float = 10.0) -> int:
        code = stop_process(self.proc, timeout)
        self._log_file.close()
        return code


# ---------------------------------------------------------------------------------------------
# Synthetic radar scans (a small world of point landmarks), when the simulator is not needed
# ---------------------------------------------------------------------------------------------
def landmark_world(
    n: int = 600, extent: float = 200.0, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) landmark positions and their RCS, along a road on the x axis."""
    rng = np.random.default_rng(seed)
    xy = np.stack([rng.uniform(-20, extent, n), rng.normal(0, 15, n)], axis=1)
    return xy, rng.uniform(-5, 25, n).astype(np.float32)


def synthetic_scan(
    world: tuple[np.ndarray, np.ndarray],
    T_map_from_sensor: np.ndarray,
    stamp_ns: int,
    seed: int = 0,
    frame_id: str = "radar",
    noise: float = 0.05,
) -> Any:
    """A planar ``Scan`` of the landmarks within 80 m and +-60 deg of the sensor."""
    from direg_core.cloud import Scan
    from direg_core.transforms import apply, invert

    xy, rcs = world
    rng = np.random.default_rng(seed)
    local = apply(invert(T_map_from_sensor), np.hstack([xy, np.zeros((len(xy), 1))]))
    r, az = np.hypot(local[:, 0], local[:, 1]), np.arctan2(local[:, 1], local[:, 0])
    keep = (r < 80) & (np.abs(az) < np.radians(60)) & (rng.random(len(xy)) < 0.9)
    pts = local[keep] + np.hstack(
        [rng.normal(0, noise, (keep.sum(), 2)), np.zeros((keep.sum(), 1))]
    )
    feats = np.stack([rcs[keep] + rng.normal(0, 1, keep.sum()), np.zeros(keep.sum())], 1)
    return Scan(
        points=pts,
        features=feats.astype(np.float32),
        feature_names=("rcs", "v_r"),
        stamp_ns=stamp_ns,
        frame_id=frame_id,
    )


def scan_msg(scan: Any) -> Any:
    """rclpy PointCloud2 of a Scan."""
    from direg_core.io.pointcloud2_encode import scan_to_pointcloud2

    return scan_to_pointcloud2(scan, msg_cls="rclpy")


def write_untrained_checkpoint(path: Path, step: int, seed: int = 0, cfg: Any = None) -> Path:
    """A checkpoint of a randomly initialised model (what hot reload and plumbing tests need)."""
    import torch

    from direg_core.config import DiregConfig
    from direg_core.model import build_model
    from direg_core.training.checkpoint import Checkpoint, save_checkpoint

    cfg = cfg or DiregConfig()
    torch.manual_seed(seed)
    model = build_model(cfg)
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    return save_checkpoint(path, Checkpoint(config=cfg, model=state, teacher=state, step=step))


def write_synthetic_drive_bags(
    out_dir: Path,
    drives: int = 2,
    scans: int = 12,
    spacing: float = 2.0,
    rate_hz: float = 10.0,
    seed: int = 0,
) -> list[Path]:
    """Small rosbag2 drives through one landmark world: the same road, lanes 3 m apart, with a
    GNSS-like coarse pose (0.3 m, 1 deg noise) and the GT pose, written by direg_core.io.bags."""
    from direg_core.io.bag_writer import write_drive_bag
    from direg_core.transforms import se2

    world = landmark_world(seed=seed)
    rng = np.random.default_rng(seed + 1)
    paths = []
    for d in range(drives):
        t0 = int((1_700_000_000 + 1000 * d) * 1e9)
        out = []
        for k in range(scans):
            T_gt = se2(spacing * k, 3.0 * d, 0.002 * k)
            s = synthetic_scan(world, T_gt, t0 + int(k * 1e9 / rate_hz), seed=100 * d + k)
            s.T_map_from_sensor_gt = T_gt
            s.T_map_from_sensor_coarse = T_gt @ se2(
                rng.normal(0, 0.3), rng.normal(0, 0.3), np.radians(rng.normal(0, 1.0))
            )
            s.drive, s.index = f"drive_{d}", k
            out.append(s)
        paths.append(write_drive_bag(out_dir / f"drive_{d}", out))
    return paths
