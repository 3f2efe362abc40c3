"""What register_node publishes: the relative pose with its covariance, the odometry (and TF), and
the correspondence views (markers, and the two clouds in the reference frame) while subscribed,
each built from a ``direg_core.registrar.Registration``; and the diagnostics publisher."""

from __future__ import annotations

from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from visualization_msgs.msg import MarkerArray

from direg_core.cloud import Scan
from direg_core.solvers.covariance import registration_covariance
from direg_core.transforms import apply, invert
from direg_ros import messages
from direg_ros.qos import output_qos

__all__ = ["RegisterOutputs", "correspondence_views", "registration_covariance"]


class RegisterOutputs:
    """register_node's publishers (relative names under the node), and how a registration and
    the odometry it gives are published. ``tf_broadcaster``: where set, odom -> base goes on TF."""

    def __init__(self, node: Node, odom_frame: str, base_frame: str) -> None:
        self.pose = node.create_publisher(
            PoseWithCovarianceStamped, "~/relative_pose", output_qos()
        )
        self.odom = node.create_publisher(Odometry, "~/odometry", output_qos())
        self.markers = node.create_publisher(MarkerArray, "~/correspondences", output_qos(2))
        self.cloud_scan = node.create_publisher(
            PointCloud2, "~/correspondences/scan", output_qos(2)
        )
        self.cloud_ref = node.create_publisher(
            PointCloud2, "~/correspondences/reference", output_qos(2)
        )
        self.diagnostics = node.create_publisher(DiagnosticArray, "/diagnostics", output_qos())
        self.tf_broadcaster: Any = None
        self.odom_frame, self.base_frame = odom_frame, base_frame
        # (stamp, T_odom_from_base) of the last odometry message: its twist is the motion since.
        self._last_odom: tuple[int, np.ndarray] | None = None

    def result(self, scan: Scan, reference: Scan, reg: Any, cov: np.ndarray) -> None:
        """The relative pose, and the correspondence views that have subscribers."""
        self.pose.publish(
            messages.relative_pose_msg(
                reg.T_target_from_source, cov, scan.stamp_ns, reference.frame_id
            )
        )
        views = correspondence_views(
            reg,
            scan.stamp_ns,
            reference.frame_id,
            markers=self.markers.get_subscription_count() > 0,
            clouds=(
                self.cloud_scan.get_subscription_count() > 0
                or self.cloud_ref.get_subscription_count() > 0
            ),
        )
        for pub, msg in zip((self.markers, self.cloud_scan, self.cloud_ref), views):
            if msg is not None:
                pub.publish(msg)

    def odometry(
        self,
        stamp_ns: int,
        T_odom_from_sensor: np.ndarray,
        cov: np.ndarray,
        T_base_from_sensor: np.ndarray,
    ) -> None:
        """The base's pose in odom (and on TF), with the twist since the last message."""
        T_b_s = T_base_from_sensor
        # odom is the base pose at the first scan: T_odom_from_base = T_b_s T_s0_from_s T_s_b
        T_odom_from_base = T_b_s @ T_odom_from_sensor @ invert(T_b_s)
        twist, twist_cov = np.zeros(6), np.eye(6) * 1e6
        if self._last_odom is not None and stamp_ns > self._last_odom[0]:
            dt = (stamp_ns - self._last_odom[0]) * 1e-9
            twist = messages.twist_between(self._last_odom[1], T_odom_from_base, dt)
            twist_cov = np.diag(np.clip(np.diag(cov), 1e-9, None)) * (2.0 / dt**2)
        self._last_odom = (stamp_ns, T_odom_from_base)
        self.odom.publish(
            messages.odometry_msg(
                T_odom_from_base,
                twist,
                cov,
                twist_cov,
                stamp_ns,
                self.odom_frame,
                self.base_frame,
            )
        )
        if self.tf_broadcaster is not None:
            self.tf_broadcaster.sendTransform(
                messages.transform_msg(T_odom_from_base, stamp_ns, self.odom_frame, self.base_frame)
            )

    def restart_odometry(self) -> None:
        """The keyframe was reset: the next odometry message has no twist."""
        self._last_odom = None


def correspondence_views(
    reg: Any, stamp_ns: int, frame_id: str, markers: bool, clouds: bool
) -> tuple[Any, Any, Any]:
    """(MarkerArray | None, scan cloud | None, reference cloud | None), in the reference frame;
    only what is asked for is built (the node asks for what has subscribers)."""
    if not (markers or clouds):
        return None, None, None
    src = _pad3(apply(reg.T_correction, reg.source_voxels.points))
    ref = _pad3(reg.target_voxels.points)
    marker_msg = scan_msg = ref_msg = None
    if markers:
        c = reg.correspondences
        marker_msg = messages.correspondence_markers(
            src[c[:, 0]], ref[c[:, 1]], reg.inliers, stamp_ns, frame_id
        )
    if clouds:
        from direg_core.io.pointcloud2_encode import scan_to_pointcloud2

        scan_msg, ref_msg = (
            scan_to_pointcloud2(
                Scan(points=pts), msg_cls="rclpy", frame_id=frame_id, stamp_ns=stamp_ns
            )
            for pts in (src, ref)
        )
    return marker_msg, scan_msg, ref_msg


def _pad3(points: np.ndarray) -> np.ndarray:
    """(N, D) -> (N, 3) with z = 0 for planar points."""
    return points if points.shape[1] == 3 else np.hstack([points, np.zeros((len(points), 1))])
