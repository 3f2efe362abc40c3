"""Builders of the ROS messages the nodes publish, and readers of those they take.

Pure functions from numpy / direg_core values to rclpy messages (and back); no node state.
Poses follow ``direg_core.transforms``: ``T_a_from_b`` maps frame b into frame a, so the pose of
frame b expressed in frame a is ``T_a_from_b``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import (
    Point,
    Pose,
    PoseWithCovarianceStamped,
    Quaternion,
    Transform,
    TransformStamped,
    Twist,
    Vector3,
)
from nav_msgs.msg import Odometry
from scipy.spatial.transform import Rotation
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from direg_core.solvers.covariance import PLANAR_FIXED_VARIANCE, covariance_from_inliers
from direg_core.transforms import invert

__all__ = ["PLANAR_FIXED_VARIANCE", "covariance_from_inliers"]  # moved to direg_core; kept here


LEVELS = {
    "OK": DiagnosticStatus.OK,
    "WARN": DiagnosticStatus.WARN,
    "ERROR": DiagnosticStatus.ERROR,
    "STALE": DiagnosticStatus.STALE,
}


def to_time(stamp_ns: int) -> Time:
    """builtin_interfaces/Time of a stamp in nanoseconds."""
    return Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def header(stamp_ns: int, frame_id: str) -> Header:
    """std_msgs/Header."""
    return Header(stamp=to_time(stamp_ns), frame_id=frame_id)


def pose_from_matrix(T: np.ndarray) -> Pose:
    """geometry_msgs/Pose of a 4x4 transform (the pose of b in a for ``T_a_from_b``)."""
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    return Pose(
        position=Point(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        orientation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)),
    )


def matrix_from_pose(pose: Any) -> np.ndarray:
    """4x4 of a geometry_msgs/Pose (rclpy or rosbags); a zero quaternion is a ValueError."""
    return _matrix(pose.position, pose.orientation)


def matrix_from_transform(transform: Any) -> np.ndarray:
    """4x4 of a geometry_msgs/Transform (``T_parent_from_child`` of a TransformStamped)."""
    return _matrix(transform.translation, transform.rotation)


def _matrix(position: Any, q: Any) -> np.ndarray:
    quat = np.array([q.x, q.y, q.z, q.w], float)
    if not np.all(np.isfinite(quat)) or np.linalg.norm(quat) < 1e-9:
        raise ValueError(f"pose orientation {quat.tolist()} is not a rotation")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quat / np.linalg.norm(quat)).as_matrix()
    T[:3, 3] = [position.x, position.y, position.z]
    if not np.all(np.isfinite(T)):
        raise ValueError("pose position is not finite")
    return T


def matrix_from_xyz_rpy(values: list[float]) -> np.ndarray:
    """4x4 of ``[x, y, z, roll, pitch, yaw]`` (m, rad; rotation applied as yaw·pitch·roll)."""
    if len(values) != 6:
        raise ValueError(f"need 6 values x y z roll pitch yaw, got {len(values)}")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", values[3:]).as_matrix()
    T[:3, 3] = values[:3]
    return T


def relative_pose_msg(
    T_reference_from_scan: np.ndarray, covariance: np.ndarray, stamp_ns: int, reference_frame: str
) -> PoseWithCovarianceStamped:
    """~/relative_pose: the scan's pose in the reference scan's frame, at the scan's stamp."""
    msg = PoseWithCovarianceStamped(header=header(stamp_ns, reference_frame))
    msg.pose.pose = pose_from_matrix(T_reference_from_scan)
    msg.pose.covariance = [float(v) for v in np.asarray(covariance, float).reshape(36)]
    return msg


def twist_between(
    T_odom_from_prev: np.ndarray, T_odom_from_cur: np.ndarray, dt_s: float
) -> np.ndarray:
    """(vx, vy, vz, wx, wy, wz) in the current child frame from two poses ``dt_s`` apart."""
    if dt_s <= 0:
        return np.zeros(6)
    T_cur_from_prev = invert(T_odom_from_cur) @ T_odom_from_prev
    T_prev_from_cur = invert(T_cur_from_prev)
    # Velocity of the child expressed in its own (current) frame.
    v = T_cur_from_prev[:3, :3] @ T_prev_from_cur[:3, 3] / dt_s
    w = Rotation.from_matrix(T_prev_from_cur[:3, :3]).as_rotvec() / dt_s
    return np.concatenate([v, w])


def odometry_msg(
    T_odom_from_base: np.ndarray,
    twist: np.ndarray,
    pose_covariance: np.ndarray,
    twist_covariance: np.ndarray,
    stamp_ns: int,
    odom_frame: str,
    base_frame: str,
) -> Odometry:
    """~/odometry: the chained pose of ``base_frame`` in ``odom_frame``, twist in ``base_frame``."""
    msg = Odometry(header=header(stamp_ns, odom_frame), child_frame_id=base_frame)
    msg.pose.pose = pose_from_matrix(T_odom_from_base)
    msg.pose.covariance = [float(v) for v in np.asarray(pose_covariance, float).reshape(36)]
    msg.twist.twist = Twist(
        linear=Vector3(x=float(twist[0]), y=float(twist[1]), z=float(twist[2])),
        angular=Vector3(x=float(twist[3]), y=float(twist[4]), z=float(twist[5])),
    )
    msg.twist.covariance = [float(v) for v in np.asarray(twist_covariance, float).reshape(36)]
    return msg


def odometry_pose(msg: Any) -> tuple[int, np.ndarray]:
    """(stamp ns, ``T_frame_from_child``) of a nav_msgs/Odometry."""
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec), matrix_from_pose(msg.pose.pose)


def transform_msg(
    T_parent_from_child: np.ndarray, stamp_ns: int, parent: str, child: str
) -> TransformStamped:
    """geometry_msgs/TransformStamped for TF."""
    p = pose_from_matrix(T_parent_from_child)
    return TransformStamped(
        header=header(stamp_ns, parent),
        child_frame_id=child,
        transform=Transform(
            translation=Vector3(x=p.position.x, y=p.position.y, z=p.position.z),
            rotation=p.orientation,
        ),
    )


def correspondence_markers(
    scan_points_in_ref: np.ndarray,
    ref_points: np.ndarray,
    inliers: np.ndarray,
    stamp_ns: int,
    frame_id: str,
    ns: str = "correspondences",
) -> MarkerArray:
    """~/correspondences: one LINE_LIST of inliers (green) and one of outliers (red), scan points
    moved into the reference frame by the estimate, so that inlier lines are short."""
    out = MarkerArray()
    for mid, (mask, rgba) in enumerate(
        [(inliers, (0.1, 0.9, 0.1, 0.9)), (~inliers, (0.9, 0.1, 0.1, 0.5))]
    ):
        m = Marker(
            header=header(stamp_ns, frame_id),
            ns=ns,
            id=mid,
            type=Marker.LINE_LIST,
            action=Marker.ADD,
        )
        m.pose.orientation.w = 1.0
        m.scale.x = 0.05
        m.color = ColorRGBA(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
        a, b = scan_points_in_ref[mask], ref_points[mask]
        for pa, pb in zip(a, b):
            m.points.append(
                Point(x=float(pa[0]), y=float(pa[1]), z=float(pa[2]) if len(pa) > 2 else 0.0)
            )
            m.points.append(
                Point(x=float(pb[0]), y=float(pb[1]), z=float(pb[2]) if len(pb) > 2 else 0.0)
            )
        out.markers.append(m)
    return out


def diagnostic_array(
    name: str, hardware_id: str, level: str, message: str, values: Mapping[str, Any], stamp_ns: int
) -> DiagnosticArray:
    """/diagnostics with one status; ``level`` is OK, WARN, ERROR or STALE."""
    status = DiagnosticStatus(
        level=LEVELS[level], name=name, message=message[:1000], hardware_id=hardware_id
    )
    status.values = [
        KeyValue(key=str(k), value=f"{v:.6g}" if isinstance(v, float) else str(v))
        for k, v in values.items()
    ]
    return DiagnosticArray(header=Header(stamp=to_time(stamp_ns)), status=[status])


def diagnostic_values(msg: Any) -> dict[str, str]:
    """``{key: value}`` of the first status of a DiagnosticArray (for tests and tools)."""
    return {kv.key: kv.value for kv in msg.status[0].values} if msg.status else {}
