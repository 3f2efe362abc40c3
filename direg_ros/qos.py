"""QoS profiles of the nodes' topics, in one place."""

from __future__ import annotations

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)


def input_qos(reliability: str, depth: int) -> QoSProfile:
    """Cloud / odometry inputs: ``sensor_data`` (best effort, as drivers publish) or ``reliable``.

    A best-effort subscription also matches reliable publishers (``ros2 bag play``, ``direg play``);
    ``reliable`` is for replays that must not lose a scan.
    """
    if reliability not in ("sensor_data", "reliable"):
        raise ValueError(f"qos reliability {reliability!r} is not 'sensor_data' or 'reliable'")
    profile = QoSProfile(depth=depth)
    profile.history = HistoryPolicy.KEEP_LAST
    profile.durability = DurabilityPolicy.VOLATILE
    profile.reliability = (
        qos_profile_sensor_data.reliability
        if reliability == "sensor_data"
        else ReliabilityPolicy.RELIABLE
    )
    return profile


def output_qos(depth: int = 10) -> QoSProfile:
    """Poses, odometry, markers: reliable, volatile (any subscriber matches it)."""
    return QoSProfile(
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
        history=HistoryPolicy.KEEP_LAST,
    )


def latched_qos() -> QoSProfile:
    """The ``~/checkpoint`` topic: reliable, transient-local, depth 1, so a late joiner gets the
    newest checkpoint path."""
    return QoSProfile(
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
        history=HistoryPolicy.KEEP_LAST,
    )
