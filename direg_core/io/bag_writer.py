"""Writing one drive as a ROS 2 bag (rosbags ``Writer``, MCAP or sqlite3) the way
``BagReader`` and ``ros2 bag play`` expect: ``/radar/points`` (sensor_msgs/PointCloud2, float32
x, y, z + features), ``/gnss/odom`` and ``/ground_truth/odom`` (nav_msgs/Odometry of ``base_link``
in ``map``), ``/tf_static`` (the mount ``base_link -> radar``, transient-local like a real static
broadcaster), and optionally ``direg_meta.json`` beside ``metadata.yaml``."""

from __future__ import annotations

import heapq
import json
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal

import numpy as np

from direg_core.cloud import Scan
from direg_core.io.bags import (
    _DEFAULTS,
    META_FILE,
    ODOMETRY,
    POINTCLOUD2,
    TF_STATIC_TOPIC,
    TFMESSAGE,
    BagError,
)
from direg_core.io.pointcloud2_encode import default_typestore, scan_to_pointcloud2
from direg_core.io.poses import PoseSample, quaternion_from_matrix
from direg_core.transforms import invert


def _time(ts: Any, stamp_ns: int) -> Any:
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def _odometry(ts: Any, stamp_ns: int, T: np.ndarray, frame: str, child: str) -> Any:
    t = ts.types
    q = quaternion_from_matrix(T[:3, :3])
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        orientation=t["geometry_msgs/msg/Quaternion"](
            x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
        ),
    )
    zero = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    return t[ODOMETRY](
        header=t["std_msgs/msg/Header"](stamp=_time(ts, stamp_ns), frame_id=frame),
        child_frame_id=child,
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)
        ),
    )


def _tf_static(ts: Any, stamp_ns: int, T: np.ndarray, parent: str, child: str) -> Any:
    t = ts.types
    q = quaternion_from_matrix(T[:3, :3])
    tf = t["geometry_msgs/msg/TransformStamped"](
        header=t["std_msgs/msg/Header"](stamp=_time(ts, stamp_ns), frame_id=parent),
        child_frame_id=child,
        transform=t["geometry_msgs/msg/Transform"](
            translation=t["geometry_msgs/msg/Vector3"](
                x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])
            ),
            rotation=t["geometry_msgs/msg/Quaternion"](
                x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
            ),
        ),
    )
    return t[TFMESSAGE](transforms=[tf])


def _latched_qos() -> list[Any]:
    """QoS of a static transform broadcaster: reliable, transient local, depth 1."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    zero = QosTime(0, 0)
    return [
        Qos(
            QosHistory.KEEP_LAST,
            1,
            QosReliability.RELIABLE,
            QosDurability.TRANSIENT_LOCAL,
            zero,
            zero,
            QosLiveliness.AUTOMATIC,
            zero,
            False,
        )
    ]


def write_drive_bag(
    path: str | Path,
    scans: Iterable[Scan],
    coarse: Iterable[PoseSample | tuple[int, np.ndarray]] | None = None,
    gt: Iterable[PoseSample | tuple[int, np.ndarray]] | None = None,
    T_base_from_radar: np.ndarray | None = None,
    *,
    storage: Literal["mcap", "sqlite3"] = "mcap",
    points_topic: str = _DEFAULTS.points_topic,
    coarse_topic: str = _DEFAULTS.coarse_topic,
    gt_topic: str = _DEFAULTS.gt_topic,
    tf_static_topic: str = TF_STATIC_TOPIC,
    map_frame: str = "map",
    base_frame: str = "base_link",
    radar_frame: str = "radar",
    metadata: dict[str, Any] | None = None,
    overwrite: bool = False,
    version: Literal[8, 9] = 8,
    typestore: Any | None = None,
) -> Path:
    """Record one drive as a rosbag2 folder at ``path``; returns ``path``.

    ``scans`` (stamp-ordered; a generator is fine, nothing is held in memory) are written on
    ``points_topic`` in ``radar_frame`` (a scan's own ``frame_id`` must match it when set).
    ``coarse`` / ``gt`` are odometry samples ``(stamp_ns, T_map_from_base)``; when ``None`` they are
    derived from each scan's ``T_map_from_sensor_coarse`` / ``_gt`` at its stamp (through the
    mount), and a topic with no sample is not created. ``T_base_from_radar`` (default identity) goes
    to ``/tf_static``. ``metadata`` (JSON-serialisable) is written as ``<path>/direg_meta.json``.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

    path = Path(path)
    ts = typestore or default_typestore()
    if storage not in ("mcap", "sqlite3"):
        raise BagError(f"storage must be 'mcap' or 'sqlite3', got {storage!r}")
    if path.exists():
        if not overwrite:
            raise BagError(f"bag {path} already exists (pass overwrite=True to replace it)")
        if not (path / "metadata.yaml").is_file():
            raise BagError(f"refusing to overwrite {path}: it is not a rosbag2 folder")
        shutil.rmtree(path)
    T_mount = np.eye(4) if T_base_from_radar is None else np.asarray(T_base_from_radar, float)
    T_radar_from_base = invert(T_mount)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    path.parent.mkdir(parents=True, exist_ok=True)

    # Odometry given explicitly is merged in time order with the scan stream (heap on stamps).
    explicit = {
        name: sorted(((int(t), np.asarray(T, float)) for t, T in samples), key=lambda r: r[0])
        for name, samples in (("coarse", coarse), ("gt", gt))
        if samples is not None
    }
    topics = {"coarse": coarse_topic, "gt": gt_topic}
    try:
        with Writer(path, version=version, storage_plugin=plugin) as writer:
            conns: dict[str, Any] = {}

            def conn(key: str, topic: str, msgtype: str, **kw: Any) -> Any:
                if key not in conns:
                    conns[key] = writer.add_connection(topic, msgtype, typestore=ts, **kw)
                return conns[key]

            def write_odom(key: str, stamp: int, T_map_from_base: np.ndarray) -> None:
                c = conn(key, topics[key], ODOMETRY)
                msg = _odometry(ts, stamp, T_map_from_base, map_frame, base_frame)
                writer.write(c, stamp, bytes(ts.serialize_cdr(msg, ODOMETRY)))

            pending: list[tuple[int, int, str, np.ndarray]] = []
            for key, rows in explicit.items():
                for k, (t, T) in enumerate(rows):
                    pending.append((t, k, key, T))
            heapq.heapify(pending)
            last = -1
            for scan in scans:
                if scan.frame_id and scan.frame_id != radar_frame:
                    raise BagError(
                        f"scan {scan.index} of drive '{scan.drive}' is in frame "
                        f"'{scan.frame_id}', the bag's radar_frame is '{radar_frame}'"
                    )
                stamp = int(scan.stamp_ns)
                if stamp < last:
                    raise BagError(
                        f"scans must be in stamp order: scan {scan.index} at {stamp} ns "
                        f"follows {last} ns"
                    )
                if last < 0:  # the mount first, stamped no later than anything else in the bag
                    t_tf = min(stamp, pending[0][0]) if pending else stamp
                    c = conn("tf", tf_static_topic, TFMESSAGE, offered_qos_profiles=_latched_qos())
                    msg = _tf_static(ts, t_tf, T_mount, base_frame, radar_frame)
                    writer.write(c, t_tf, bytes(ts.serialize_cdr(msg, TFMESSAGE)))
                last = stamp
                while pending and pending[0][0] <= stamp:
                    t, _, key, T = heapq.heappop(pending)
                    write_odom(key, t, T)
                for key, T_sensor in (
                    ("coarse", scan.T_map_from_sensor_coarse),
                    ("gt", scan.T_map_from_sensor_gt),
                ):
                    if key not in explicit and T_sensor is not None:
                        write_odom(key, stamp, T_sensor @ T_radar_from_base)
                msg = scan_to_pointcloud2(scan, frame_id=radar_frame, typestore=ts)
                c = conn("points", points_topic, POINTCLOUD2)
                writer.write(c, stamp, bytes(ts.serialize_cdr(msg, POINTCLOUD2)))
            while pending:
                t, _, key, T = heapq.heappop(pending)
                write_odom(key, t, T)
            if last < 0:
                raise BagError(f"no scans to write to {path}")
    except WriterError as e:
        shutil.rmtree(path, ignore_errors=True)
        raise BagError(f"cannot write bag {path}: {e}") from None
    except BaseException:
        shutil.rmtree(path, ignore_errors=True)  # no half-written bag that looks valid
        raise
    if metadata is not None:
        write_bag_metadata(path, metadata)
    return path


def write_bag_metadata(bag: str | Path, metadata: dict[str, Any]) -> Path:
    """Write ``metadata`` as ``<bag>/direg_meta.json`` (rosbag2 tools ignore extra files)."""
    out = Path(bag) / META_FILE
    try:
        out.write_text(json.dumps(metadata, indent=2, sort_keys=True, default=_json_default))
    except (TypeError, ValueError) as e:
        raise BagError(f"metadata for {bag} is not JSON-serialisable: {e}") from None
    return out


def read_bag_metadata(bag: str | Path) -> dict[str, Any] | None:
    """``<bag>/direg_meta.json`` as a dict, or None where the bag has none."""
    p = Path(bag)
    p = (p if p.is_dir() else p.parent) / META_FILE
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise BagError(f"{p} is not valid JSON: {e}") from None


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.integer, np.floating)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")
