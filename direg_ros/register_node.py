"""register_node: online registration of radar scans with a DiReg checkpoint (a thin rclpy shell).

Inputs (relative names; remap them): ``points`` (pairing ``consecutive``) or ``points_source`` +
``points_target`` (pairing ``synced``), all sensor_msgs/PointCloud2; ``initial_guess``
(nav_msgs/Odometry, optional); ``~/checkpoint`` (std_msgs/String, transient local).
Outputs: ``~/relative_pose`` (PoseWithCovarianceStamped: the scan's pose in the reference scan's
frame, stamped with the scan's stamp), ``~/odometry`` (consecutive only), ``~/correspondences``
(MarkerArray) + ``~/correspondences/{scan,reference}`` (PointCloud2) while subscribed,
``/diagnostics``, TF ``odom -> base_frame`` where tf2_ros is installed; service ``~/reload``.

Roles: the *reference* is the keyframe (consecutive) or the ``points_source`` cloud (synced); the
*scan* is the newest cloud (consecutive) or the ``points_target`` cloud (synced). The registrar gets
(source = scan, target = reference), so it returns ``T_reference_from_scan`` directly: the target's
pose in the source frame of the issue's wording.
"""

from __future__ import annotations

import concurrent.futures
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import rclpy
import torch
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger

from direg_core.cloud import Scan
from direg_core.errors import DiregError, DiregInputError
from direg_core.threads import limit_threads
from direg_core.transforms import invert
from direg_ros import messages
from direg_ros.entry import node_main, spin_node
from direg_ros.keyframes import KeyframeTracker
from direg_ros.model_loading import LoadedModel, ModelHandoff, load_registrar, resolve_device
from direg_ros.params import RegisterNodeParams, declare_overrides, declare_parameters
from direg_ros.qos import input_qos, latched_qos
from direg_ros.register_stats import RegisterStats
from direg_ros.registration_outputs import RegisterOutputs, registration_covariance
from direg_ros.service_thread import ServiceThread
from direg_ros.sync import PoseBuffer, StampSynchroniser

try:  # tf2_ros is part of a full ROS install, not of the PyPI wheels
    from tf2_ros import Buffer as TfBuffer
    from tf2_ros import TransformBroadcaster, TransformListener
except ImportError:  # pragma: no cover - depends on the install
    TfBuffer = TransformBroadcaster = TransformListener = None

SUMMARY = """register_node: registers each radar scan against a keyframe (or a synced pair) with a
DiReg checkpoint and publishes relative poses, odometry, correspondences and diagnostics.

topics (relative names: remap them, e.g. -r points:=/radar/points):
  in   points                      sensor_msgs/PointCloud2   pairing consecutive
  in   points_source, points_target sensor_msgs/PointCloud2  pairing synced
  in   initial_guess               nav_msgs/Odometry          use_initial_guess
  in   ~/checkpoint                std_msgs/String            transient local: hot reload
  out  ~/relative_pose             geometry_msgs/PoseWithCovarianceStamped
  out  ~/odometry                  nav_msgs/Odometry          consecutive
  out  ~/correspondences           visualization_msgs/MarkerArray (+ /scan, /reference clouds)
  out  /diagnostics                diagnostic_msgs/DiagnosticArray
  srv  ~/reload                    std_srvs/Trigger"""


class RegisterNode(Node):
    """rclpy shell around ``Registrar``: decode, pair, register, publish; never dies on input."""

    def __init__(self, node_name: str = "register_node", **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.p = declare_parameters(self, RegisterNodeParams)
        # The checkpoint's registration settings, less what the user set by the same names.
        self.overrides = declare_overrides(self)
        limit_threads(self.p.num_threads)
        self.device = resolve_device(self.p.device, self.get_logger().warning)
        self.stats = RegisterStats()
        self.tracker = KeyframeTracker(
            self.p.keyframe_distance_m,
            self.p.keyframe_angle_deg,
            self.p.keyframe_reset_after_failures,
        )
        self.sync: StampSynchroniser[Scan] = StampSynchroniser(
            int(self.p.sync_slop_s * 1e9), self.p.sync_queue_size
        )
        self.poses = PoseBuffer(int(self.p.initial_guess_max_gap_s * 1e9))
        # Scans waiting for the initial guess at their stamp, in arrival order: (deadline, scan,
        # what to do with it). Each guess and a timer drain them; no callback ever blocks.
        self._pending: deque[tuple[float, Scan, Callable[[Scan], None]]] = deque()
        self._guess_child_frame = ""
        self._stream_frame = self.p.sensor_frame
        self._T_base_from_sensor = messages.matrix_from_xyz_rpy(list(self.p.base_from_sensor))
        self._mount_from_tf = False
        self._last_scan: Scan | None = None
        # Model: the active one is touched only by callbacks; a loaded one (the loader thread's)
        # waits in the handoff until the next scan callback swaps it in.
        self.model: LoadedModel | None = None
        self._handoff = ModelHandoff()
        self._loader = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="direg_reload")
        self._last_checkpoint_topic = ""
        self._level, self._message = "OK", "waiting for scans"
        self._published_state: tuple[str, str] = ("", "")

        # Every callback is in the node's default (mutually exclusive) group: one runs at a time
        # whatever executor spins the node, so the pending queue and the model need no lock.
        qin = input_qos(self.p.qos_reliability, self.p.qos_depth)
        self.out = RegisterOutputs(self, self.p.odom_frame, self.p.base_frame)
        if self.p.pairing == "consecutive":
            self.create_subscription(PointCloud2, "points", self._on_points, qin)
        else:
            self.create_subscription(
                PointCloud2,
                "points_source",
                lambda m: self._on_synced("source", m),
                qin,
            )
            self.create_subscription(
                PointCloud2,
                "points_target",
                lambda m: self._on_synced("target", m),
                qin,
            )
        if self.p.use_initial_guess:
            self.create_subscription(Odometry, "initial_guess", self._on_initial_guess, qin)
        self.create_subscription(
            String,
            "~/checkpoint",
            self._on_checkpoint_topic,
            latched_qos(),
        )
        # ~/reload waits for the loader thread: on its own thread, so the scans never wait on it.
        self._service_thread = ServiceThread(self)
        self._service_thread.create_service(Trigger, "reload", self._on_reload)
        self.create_timer(self.p.diagnostics_period_s, self._on_timer)
        if self.p.use_initial_guess:  # a scan whose guess never comes goes on after its wait
            period = min(0.05, max(0.005, self.p.initial_guess_wait_s / 4))
            self.create_timer(period, self._drain_pending)

        self.tf_buffer = None
        if self.p.publish_tf:
            if TransformBroadcaster is None:
                self.get_logger().warning(
                    "tf2_ros is not installed: TF odom -> base is not "
                    "published (~/odometry still is)"
                )
            else:
                self.out.tf_broadcaster = TransformBroadcaster(self)
        if TfBuffer is not None:
            self.tf_buffer = TfBuffer()
            self._tf_listener = TransformListener(self.tf_buffer, self)

        if self.p.checkpoint:
            # Synchronous at start: a replay with reliable QoS then loses no scan to a cold model.
            try:
                self.model = self._load(self.p.checkpoint)
            except DiregError as e:
                self._set_state("ERROR", f"checkpoint not loaded: {e}")
                self.get_logger().error(str(e))
        else:
            self._set_state("WARN", "no model loaded: set 'checkpoint' or publish on ~/checkpoint")
        self.get_logger().info(
            f"register_node up: pairing={self.p.pairing} device={self.device} "
            f"qos={self.p.qos_reliability}/{self.p.qos_depth} threads={torch.get_num_threads()} "
            f"overrides={self.overrides or 'none'} model="
            f"{self.model.version if self.model else 'none'}"
        )

    # -- model loading -------------------------------------------------------------------------
    def _load(self, path: str) -> LoadedModel:
        loaded = load_registrar(path, self.device, self.overrides, self._last_scan)
        self.get_logger().info(f"loaded {loaded.version} from {path} in {loaded.load_s:.2f} s")
        return loaded

    def request_reload(self, path: str) -> concurrent.futures.Future:
        """Load ``path`` on the worker thread; the result is swapped in between callbacks.

        The future resolves to ``(ok, message)``; on failure the current model stays.
        """

        def work() -> tuple[bool, str]:
            try:
                loaded = self._load(path)
            except Exception as e:  # never let a bad file take the node down
                msg = (
                    f"reload of {path!r} failed, keeping "
                    f"{self.model.version if self.model else 'no model'}: {e}"
                )
                self.get_logger().error(msg)
                self._handoff.fail(msg)
                return False, msg
            self._handoff.offer(loaded)
            return True, f"loaded {loaded.version}; active from the next scan"

        return self._loader.submit(work)

    def _swap_pending_model(self) -> None:
        loaded, errors = self._handoff.take()
        for msg in errors:
            self.stats.reloads_failed += 1
            self._set_state("WARN", msg)
        if loaded is None:
            return
        old = self.model.version if self.model else "none"
        self.model = loaded
        self.stats.reloads_ok += 1
        self.get_logger().info(f"model swapped: {old} -> {loaded.version}")
        self._set_state("OK", f"model {loaded.version} active")

    def _on_checkpoint_topic(self, msg: String) -> None:
        path = msg.data.strip()
        if not path or path == self._last_checkpoint_topic:
            return
        self._last_checkpoint_topic = path
        self.get_logger().info(f"~/checkpoint announced {path}: reloading")
        self.request_reload(path)

    def _on_reload(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        path = self.get_parameter("checkpoint").value or self._last_checkpoint_topic
        if not path:
            response.success, response.message = (
                False,
                "no checkpoint path: set the 'checkpoint' parameter or publish one on ~/checkpoint",
            )
            return response
        # The load runs on the loader thread; this service thread waits for it, the scans go on.
        response.success, response.message = self.request_reload(path).result()
        return response

    # -- inputs --------------------------------------------------------------------------------
    def _on_initial_guess(self, msg: Odometry) -> None:
        try:
            stamp, T = messages.odometry_pose(msg)
        except ValueError as e:
            self._warn_throttled(f"initial_guess message ignored: {e}")
            return
        self.poses.add(stamp, T)
        self._guess_child_frame = msg.child_frame_id
        self._drain_pending()

    def _decode(self, msg: PointCloud2, role: str = "points") -> Scan | None:
        """Decode and validate a cloud; None (counted, reported) when it is unusable."""
        from direg_core.io.pointcloud2 import pointcloud2_to_scan

        self.stats.scans_received += 1
        try:
            fields = self.model.registrar.cfg.voxel.feature_fields if self.model else None
            scan = pointcloud2_to_scan(msg, fields)
            frame = scan.frame_id
            if not frame:
                raise DiregInputError("cloud has an empty header.frame_id")
            if self.p.pairing == "consecutive":
                if not self._stream_frame:
                    self._stream_frame = frame
                elif frame != self._stream_frame:
                    raise DiregInputError(
                        f"cloud frame_id '{frame}' is not the stream's frame "
                        f"'{self._stream_frame}' (parameter sensor_frame)"
                    )
            elif self.p.sensor_frame and frame != self.p.sensor_frame:
                raise DiregInputError(
                    f"cloud frame_id '{frame}' is not sensor_frame '{self.p.sensor_frame}'"
                )
        except DiregError as e:
            self._reject(f"{role}: rejected cloud: {e}")
            return None
        except Exception as e:  # a decoder bug must not kill the node either
            self._reject(f"{role}: rejected cloud ({type(e).__name__}): {e}")
            return None
        return scan

    def _reject(self, why: str) -> None:
        self.stats.inputs_rejected += 1
        self._set_state("WARN", why)
        self._warn_throttled(why)

    def _when_guessed(self, scan: Scan, then: Callable[[Scan], None]) -> None:
        """``then(scan)`` once the initial guess at its stamp is in, or ``initial_guess_wait_s``
        has passed (at once without ``use_initial_guess``); scans keep their order."""
        if not self.p.use_initial_guess:
            then(scan)
            return
        self._pending.append((time.monotonic() + self.p.initial_guess_wait_s, scan, then))
        self._drain_pending()

    def _drain_pending(self) -> None:
        while self._pending:
            deadline, scan, then = self._pending[0]
            if self.poses.awaits(scan.stamp_ns) and time.monotonic() < deadline:
                return
            self._pending.popleft()
            then(self._coarse_pose(scan))

    def _coarse_pose(self, scan: Scan) -> Scan:
        """Attach ``T_map_from_sensor_coarse`` from the initial guess, where one is close enough."""
        if not self.p.use_initial_guess:
            return scan
        T_map_from_child, child = self.poses.pose_at(scan.stamp_ns), self._guess_child_frame
        if T_map_from_child is None:
            self._warn_throttled(
                f"no initial_guess near scan stamp {scan.stamp_ns * 1e-9:.3f}: "
                "registering without prior (initial_guess_max_gap_s)"
            )
            return scan
        T_child_from_sensor = np.eye(4) if child == scan.frame_id else self._base_from_sensor(scan)
        scan.T_map_from_sensor_coarse = T_map_from_child @ T_child_from_sensor
        return scan

    def _base_from_sensor(self, scan: Scan) -> np.ndarray:
        if self.tf_buffer is not None and not self._mount_from_tf:
            try:
                tf = self.tf_buffer.lookup_transform(
                    self.p.base_frame, scan.frame_id, rclpy.time.Time()
                )
                self._T_base_from_sensor = messages.matrix_from_transform(tf.transform)
                self._mount_from_tf = True
            except Exception:  # not (yet) on TF: the base_from_sensor parameter stands in
                pass
        return self._T_base_from_sensor

    # -- pairing -------------------------------------------------------------------------------
    def _on_points(self, msg: PointCloud2) -> None:
        self._swap_pending_model()
        scan = self._decode(msg)
        if scan is not None:
            self._when_guessed(scan, self._on_scan)

    def _on_scan(self, scan: Scan) -> None:
        self._last_scan = scan
        kf = self.tracker.keyframe
        if kf is None:
            self.tracker.start(scan, scan.T_map_from_sensor_coarse, np.eye(4))
            self._publish_odometry(scan.stamp_ns, np.eye(4), np.zeros((6, 6)))
            return
        if scan.stamp_ns == kf.scan.stamp_ns:
            self._reject(f"cloud stamp {scan.stamp_ns * 1e-9:.6f} repeats the keyframe's: skipped")
            return
        if scan.stamp_ns < kf.scan.stamp_ns:
            why = (
                f"stamps went backwards by {(kf.scan.stamp_ns - scan.stamp_ns) * 1e-9:.3f} s "
                "(a replay restarted?): keyframe reset to this scan"
            )
            self.tracker.reset(scan, scan.T_map_from_sensor_coarse)
            self.out.restart_odometry()
            self.stats.keyframe_resets += 1
            self._reject(why)
            return
        # no coarse pose on a side: no prior (a global search, the prior gate off)
        reg = self._register(scan, kf.scan, self.tracker.guess(scan.T_map_from_sensor_coarse))
        if reg is None or not reg.ok:
            if self.tracker.reject(scan, scan.T_map_from_sensor_coarse):
                self.stats.keyframe_resets += 1
                self.out.restart_odometry()
            return
        cov = self._covariance(reg)
        T_odom, cov_odom, _ = self.tracker.accept(
            scan, reg.T_target_from_source, scan.T_map_from_sensor_coarse, cov
        )
        self.out.result(scan, kf.scan, reg, cov)
        self._publish_odometry(scan.stamp_ns, T_odom, cov_odom)

    def _on_synced(self, role: str, msg: PointCloud2) -> None:
        self._swap_pending_model()
        scan = self._decode(msg, f"points_{role}")
        if scan is not None:
            self._when_guessed(scan, lambda s: self._on_synced_scan(role, s))

    def _on_synced_scan(self, role: str, scan: Scan) -> None:
        self._last_scan = scan
        dropped = self.sync.dropped
        pair = self.sync.add(role, scan.stamp_ns, scan)
        self.stats.sync_dropped = self.sync.dropped
        if self.sync.dropped > dropped:
            self._warn_throttled(
                f"synchroniser dropped {self.sync.dropped - dropped} cloud(s) "
                f"with no partner within {self.p.sync_slop_s} s"
            )
        if pair is None:
            return
        reference, scan = pair.source, pair.target
        prior = None
        if (
            reference.T_map_from_sensor_coarse is not None
            and scan.T_map_from_sensor_coarse is not None
        ):
            prior = invert(reference.T_map_from_sensor_coarse) @ scan.T_map_from_sensor_coarse
        reg = self._register(scan, reference, prior)
        if reg is not None and reg.ok:
            self.out.result(scan, reference, reg, self._covariance(reg))

    # -- registration and outputs --------------------------------------------------------------
    def _register(self, scan: Scan, reference: Scan, prior: np.ndarray | None) -> Any:
        """``Registrar.register(scan -> reference)`` (``prior`` None: none known); None or a
        failed result is reported."""
        if self.model is None:
            self._fail(
                "no model loaded: set 'checkpoint', publish on ~/checkpoint or call ~/reload"
            )
            return None
        try:
            reg = self.model.registrar.register(scan, reference, prior)
        except DiregError as e:
            self._fail(f"registration refused the pair: {e}")
            return None
        except Exception as e:  # a solver / network error on odd input: report, carry on
            self._fail(f"registration raised {type(e).__name__}: {e}")
            return None
        self.stats.last_runtime_s = reg.runtime_s
        self.stats.runtimes_s.append(reg.runtime_s)
        self.stats.last_inlier_ratio = reg.inlier_ratio
        self.stats.last_num_inliers = reg.num_inliers
        if not np.all(np.isfinite(reg.T_target_from_source)):
            self._fail("registration gave a non-finite pose")
            return None
        if not reg.ok:
            self._fail(f"registration failed: {reg.reason}")
            return reg
        self.stats.registrations_ok += 1
        self.stats.consecutive_failures = 0
        self._set_state(
            "OK",
            f"registered: inlier ratio {reg.inlier_ratio:.3f}, "
            f"{reg.num_inliers} inliers, {reg.runtime_s * 1e3:.0f} ms",
        )
        return reg

    def _fail(self, why: str) -> None:
        self.stats.registrations_failed += 1
        self.stats.consecutive_failures += 1
        self._set_state("WARN", why)
        self._warn_throttled(why)

    def _covariance(self, reg: Any) -> np.ndarray:
        return registration_covariance(reg, self.model.registrar.cfg.voxel)

    def _publish_odometry(
        self, stamp_ns: int, T_odom_from_sensor: np.ndarray, cov: np.ndarray
    ) -> None:
        self.out.odometry(stamp_ns, T_odom_from_sensor, cov, self._T_base_from_sensor)

    # -- diagnostics ---------------------------------------------------------------------------
    def _set_state(self, level: str, message: str) -> None:
        self._level, self._message = level, message
        if level != "OK" or self._published_state[0] != "OK":
            self._publish_diagnostics()

    def _on_timer(self) -> None:
        self._swap_pending_model()
        self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        values = {
            "model_version": self.model.version if self.model else "none",
            "model_path": self.model.path if self.model else "",
            "device": self.device,
            "pairing": self.p.pairing,
            "keyframes": self.tracker.keyframes,
            **self.stats.as_values(),
        }
        now = self.get_clock().now().nanoseconds
        self.out.diagnostics.publish(
            messages.diagnostic_array(
                f"{self.get_name()}: registration",
                self._stream_frame or "radar",
                self._level,
                self._message,
                values,
                now,
            )
        )
        self._published_state = (self._level, self._message)

    def _warn_throttled(self, text: str) -> None:
        self.get_logger().warning(text, throttle_duration_sec=self.p.log_throttle_s)

    def destroy_node(self) -> None:
        self._loader.shutdown(wait=False, cancel_futures=True)
        self._service_thread.close()
        super().destroy_node()


def run(args: Sequence[str] | None = None, node_name: str = "register_node") -> int:
    """Start rclpy and spin a ``RegisterNode`` until shutdown, on one executor thread."""
    # Under a 13 Hz stream rclpy's MultiThreadedExecutor kept its wait loop at 100 % of a core,
    # and the node took 40 % of the scans at 220 ms; single-threaded it takes all of them
    # (python -m bench.perf.register_node --quick; docs/RESULTS.md 2026-12-24, sixth).
    return spin_node(RegisterNode, node_name, args)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (``ros2 run direg_ros register_node``); ``--help`` prints the parameters."""
    return node_main(argv, RegisterNodeParams, "register_node", SUMMARY, run)


if __name__ == "__main__":
    sys.exit(main())
