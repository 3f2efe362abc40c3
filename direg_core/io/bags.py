"""ROS 2 (and ROS 1) bags <-> Scans, through rosbags: no ROS install needed.

Reading: ``BagReader`` takes any number of bags (rosbag2 folders, bare ``.mcap`` / ``.db3`` files,
ROS 1 ``.bag`` files, or folders holding such bags). Each bag is one drive. Per scan on the points
topic it yields a ``Scan`` with ``header.stamp``, frame, points and features, and the coarse (GNSS)
and ground-truth poses of the *sensor*: the nav_msgs/Odometry poses of the vehicle, interpolated to
the scan stamp, composed with the sensor mount from ``/tf_static``
(``T_map_from_sensor = T_map_from_base(t) @ T_base_from_sensor``; identity when no mount is recorded).

Writing: ``write_drive_bag`` records one drive the way the reader (and ``ros2 bag play``) expects:
``/radar/points`` (sensor_msgs/PointCloud2, float32 x, y, z + features), ``/gnss/odom`` and
``/ground_truth/odom`` (nav_msgs/Odometry of ``base_link`` in ``map``), ``/tf_static`` (the mount
``base_link -> radar``, transient-local like a real static broadcaster), and optionally
``direg_meta.json`` beside ``metadata.yaml``.
"""
from __future__ import annotations

import heapq
import json
import shutil
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np

from direg_core.cloud import Scan
from direg_core.config import DataConfig
from direg_core.errors import DiregInputError, PointCloud2Error
from direg_core.io.pointcloud2 import default_typestore, pointcloud2_to_scan, scan_to_pointcloud2
from direg_core.transforms import invert

_DEFAULTS = DataConfig()
TF_STATIC_TOPIC = _DEFAULTS.tf_static_topic
META_FILE = "direg_meta.json"
ODOMETRY = "nav_msgs/msg/Odometry"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
TFMESSAGE = "tf2_msgs/msg/TFMessage"
BAG_SUFFIXES = (".mcap", ".db3", ".bag")


class BagError(DiregInputError):
    """A bag that cannot be read or written, or lacks what was asked of it (names the bag)."""


# ---------------------------------------------------------------------------------------------
# Poses: quaternions and interpolation
# ---------------------------------------------------------------------------------------------
def quaternion_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of a 3x3 rotation (Shepperd's method, stable)."""
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.asarray(q, dtype=np.float64)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def matrix_from_quaternion(q: np.ndarray) -> np.ndarray:
    """3x3 rotation of a quaternion (x, y, z, w); normalised first (bags hold rounded ones)."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (shortest arc), u in [0, 1]."""
    d = float(np.dot(q0, q1))
    if d < 0:  # q and -q are the same rotation: take the short way round
        q1, d = -q1, -d
    if d > 0.9995:  # nearly equal: lerp is exact to 1e-7 and avoids dividing by sin(~0)
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(d)
    return (np.sin((1 - u) * theta) * q0 + np.sin(u * theta) * q1) / np.sin(theta)


class PoseSample(NamedTuple):
    """One odometry pose: ``T_map_from_base`` (4x4) at ``stamp_ns``."""

    stamp_ns: int
    T_map_from_base: np.ndarray


class PoseTrack:
    """Time-stamped poses of one frame, interpolated linearly in translation and by slerp.

    ``at`` never extrapolates: a stamp before the first or after the last sample, or inside a gap
    longer than ``max_gap_ns`` between two samples, has no pose (``None``); a training pair built
    on an invented pose would teach the network the invention.
    """

    def __init__(self, samples: Iterable[PoseSample | tuple[int, np.ndarray]],
                 child_frame_id: str = "") -> None:
        rows = sorted(((int(t), np.asarray(T, dtype=np.float64)) for t, T in samples),
                      key=lambda r: r[0])
        self.child_frame_id = child_frame_id
        self.stamps_ns = np.array([t for t, _ in rows], dtype=np.int64)
        self.translations = np.array([T[:3, 3] for _, T in rows]).reshape(-1, 3)
        self.quaternions = np.array([quaternion_from_matrix(T[:3, :3]) for _, T in rows]).reshape(-1, 4)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def at(self, stamp_ns: int, max_gap_ns: int | None = None) -> np.ndarray | None:
        """``T_map_from_base`` at ``stamp_ns``, or ``None`` outside the track or across a gap."""
        t = self.stamps_ns
        if len(t) == 0 or stamp_ns < t[0] or stamp_ns > t[-1]:
            return None
        i = int(np.searchsorted(t, stamp_ns, side="right")) - 1
        T = np.eye(4)
        if t[i] == stamp_ns:
            T[:3, :3] = matrix_from_quaternion(self.quaternions[i])
            T[:3, 3] = self.translations[i]
            return T
        dt = int(t[i + 1] - t[i])
        if max_gap_ns is not None and dt > max_gap_ns:
            return None
        u = (stamp_ns - int(t[i])) / dt
        T[:3, :3] = matrix_from_quaternion(slerp(self.quaternions[i], self.quaternions[i + 1], u))
        T[:3, 3] = (1 - u) * self.translations[i] + u * self.translations[i + 1]
        return T


def _stamp_ns(header: Any, fallback: int) -> int:
    stamp_ns = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
    return stamp_ns if stamp_ns > 0 else fallback  # unset driver clocks: use the bag's time


def _transform_matrix(translation: Any, rotation: Any) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = matrix_from_quaternion(np.array([rotation.x, rotation.y, rotation.z, rotation.w]))
    T[:3, 3] = [translation.x, translation.y, translation.z]
    return T


class StaticTransforms:
    """The /tf_static tree: ``T_parent_from_child`` per child frame, chained on request."""

    def __init__(self) -> None:
        self.edges: dict[str, tuple[str, np.ndarray]] = {}

    def add(self, parent: str, child: str, T_parent_from_child: np.ndarray) -> None:
        """Record one static transform (a later one for the same child replaces it)."""
        self.edges[child.lstrip("/")] = (parent.lstrip("/"), T_parent_from_child)

    def lookup(self, target: str, source: str) -> np.ndarray | None:
        """``T_target_from_source`` when ``target`` is an ancestor of ``source``, else None."""
        target, f = target.lstrip("/"), source.lstrip("/")
        T = np.eye(4)
        for _ in range(len(self.edges) + 1):
            if f == target:
                return T
            if f not in self.edges:
                return None
            parent, T_pf = self.edges[f]
            T, f = T_pf @ T, parent
        return None  # a cycle


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------
class TopicSummary(NamedTuple):
    """Message type and count of one topic (summed over the reader's bags)."""

    msgtype: str
    msgcount: int


@dataclass
class DrivePoses:
    """What a bag says about where its sensor was: the two tracks and the static tree."""

    coarse: PoseTrack | None
    gt: PoseTrack | None
    static: StaticTransforms
    has_tf_static: bool


def find_bags(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    """Expand paths into bags: a rosbag2 folder (``metadata.yaml``), a ``.mcap``/``.db3``/``.bag``
    file, or a folder searched (recursively, sorted) for those."""
    items = [paths] if isinstance(paths, (str, Path)) else list(paths)
    if not items:
        raise BagError("no bag paths given")
    out: list[Path] = []
    for item in items:
        p = Path(item)
        if not p.exists():
            raise BagError(f"bag path {p} does not exist")
        if p.is_file() or (p / "metadata.yaml").is_file():
            out.append(p)
            continue
        found = sorted(q.parent for q in p.rglob("metadata.yaml"))
        inside = [q for q in sorted(p.rglob("*")) if q.suffix in BAG_SUFFIXES and q.is_file()
                  and not any(d in q.parents for d in found)]
        if not found and not inside:
            raise BagError(f"{p} is neither a bag nor a folder holding bags (no metadata.yaml, "
                           f"{', '.join(BAG_SUFFIXES)})")
        out.extend(sorted(found + inside))
    return out


class BagReader:
    """Scans from any number of bags, one drive per bag, in bag then time order.

    ``topics()`` and ``len()`` summarise without decoding; iterating yields ``Scan`` objects with
    ``drive`` = the bag's name and ``index`` = the scan's position in its drive. Nothing stays
    open between iterations. Topics missing from a bag give ``None`` poses (coarse, GT) or an
    identity mount (``/tf_static``); a missing points topic is an error.
    """

    def __init__(self, paths: str | Path | Sequence[str | Path], *,
                 points_topic: str = _DEFAULTS.points_topic,
                 coarse_topic: str | None = _DEFAULTS.coarse_topic,
                 gt_topic: str | None = _DEFAULTS.gt_topic,
                 tf_static_topic: str | None = TF_STATIC_TOPIC,
                 feature_names: Sequence[str] | None = None,
                 max_pose_gap_s: float = _DEFAULTS.max_pose_gap_s,
                 skip_empty: bool = True) -> None:
        """``max_pose_gap_s``: odometry samples further apart than this are not interpolated
        across (a GNSS outage must not become a straight-line pose). ``skip_empty``: scans with no
        finite point are skipped (``skipped_empty`` counts them) instead of raising."""
        self.bags = find_bags(paths)
        self.points_topic = points_topic
        self.coarse_topic = coarse_topic
        self.gt_topic = gt_topic
        self.tf_static_topic = tf_static_topic
        self.feature_names = None if feature_names is None else tuple(feature_names)
        self.max_pose_gap_ns = int(max_pose_gap_s * 1e9)
        self.skip_empty = skip_empty
        self.skipped_empty = 0
        self._topics: dict[Path, dict[str, TopicSummary]] = {}

    @classmethod
    def from_config(cls, cfg: DataConfig, paths: Sequence[str | Path] | None = None,
                    **kwargs: Any) -> BagReader:
        """A reader on ``paths`` (default ``cfg.paths``) with the topics and pose gap of ``cfg``."""
        return cls(paths if paths is not None else cfg.paths, points_topic=cfg.points_topic,
                   coarse_topic=cfg.coarse_topic, gt_topic=cfg.gt_topic,
                   tf_static_topic=cfg.tf_static_topic, max_pose_gap_s=cfg.max_pose_gap_s,
                   **kwargs)

    # -- summaries ------------------------------------------------------------------------
    def _open(self, bag: Path) -> Any:
        from rosbags.highlevel import AnyReader, AnyReaderError
        try:
            reader = AnyReader([bag], default_typestore=default_typestore())
            reader.open()
        except (AnyReaderError, OSError, ValueError, KeyError) as e:
            raise BagError(f"cannot read bag {bag}: {e}") from None
        return reader

    def bag_topics(self, bag: Path) -> dict[str, TopicSummary]:
        """Topics of one bag: name -> (msgtype, msgcount)."""
        if bag not in self._topics:
            reader = self._open(bag)
            try:
                self._topics[bag] = {name: TopicSummary(info.msgtype or "", int(info.msgcount))
                                     for name, info in reader.topics.items()}
            finally:
                reader.close()
        return self._topics[bag]

    def topics(self) -> dict[str, TopicSummary]:
        """Topics over all bags: name -> (msgtype, total msgcount)."""
        out: dict[str, TopicSummary] = {}
        for bag in self.bags:
            for name, s in self.bag_topics(bag).items():
                prev = out.get(name)
                out[name] = TopicSummary(s.msgtype, s.msgcount + (prev.msgcount if prev else 0))
        return out

    def __len__(self) -> int:
        """Number of points messages over all bags (empty scans included)."""
        return sum(self._points_summary(bag).msgcount for bag in self.bags)

    def _points_summary(self, bag: Path) -> TopicSummary:
        topics = self.bag_topics(bag)
        s = topics.get(self.points_topic)
        if s is None:
            raise BagError(f"bag {bag} has no topic '{self.points_topic}' (topics: "
                           f"{', '.join(sorted(topics)) or 'none'}); set data.points_topic")
        if s.msgtype != POINTCLOUD2:
            raise BagError(f"bag {bag}: topic '{self.points_topic}' holds {s.msgtype}, not "
                           f"{POINTCLOUD2}")
        return s

    # -- poses ------------------------------------------------------------------------------
    def _read_poses(self, bag: Path, reader: Any) -> DrivePoses:
        wanted = {t for t in (self.coarse_topic, self.gt_topic, self.tf_static_topic) if t}
        conns = [c for c in reader.connections if c.topic in wanted]
        samples: dict[str, list[PoseSample]] = {}
        child: dict[str, str] = {}
        static = StaticTransforms()
        has_tf = False
        for conn, t_bag, raw in reader.messages(connections=conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as e:  # noqa: BLE001 - rosbags raises several types; name the place
                raise BagError(f"bag {bag}: cannot decode a {conn.msgtype} on {conn.topic} at "
                               f"{t_bag} ns: {e}") from None
            if conn.topic == self.tf_static_topic:
                if conn.msgtype != TFMESSAGE:
                    continue
                has_tf = True
                for tf in msg.transforms:
                    static.add(tf.header.frame_id, tf.child_frame_id,
                               _transform_matrix(tf.transform.translation, tf.transform.rotation))
            elif conn.msgtype == ODOMETRY:
                p = msg.pose.pose
                T = _transform_matrix(p.position, p.orientation)
                samples.setdefault(conn.topic, []).append(PoseSample(_stamp_ns(msg.header, t_bag), T))
                child.setdefault(conn.topic, msg.child_frame_id)
            else:
                raise BagError(f"bag {bag}: topic '{conn.topic}' holds {conn.msgtype}, not "
                               f"{ODOMETRY}")

        def track(topic: str | None) -> PoseTrack | None:
            if not topic or topic not in samples:
                return None
            return PoseTrack(samples[topic], child.get(topic, ""))
        return DrivePoses(track(self.coarse_topic), track(self.gt_topic), static, has_tf)

    def read_poses(self, bag: str | Path) -> DrivePoses:
        """The odometry tracks and static transforms of one bag."""
        bag = Path(bag)
        reader = self._open(bag)
        try:
            return self._read_poses(bag, reader)
        finally:
            reader.close()

    # -- scans --------------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Scan]:
        self.skipped_empty = 0
        for bag in self.bags:
            yield from self.read_drive(bag)

    def read_drive(self, bag: str | Path) -> Iterator[Scan]:
        """The scans of one bag, in bag-time order, with interpolated sensor poses."""
        bag = Path(bag)
        self._points_summary(bag)
        drive = bag.stem if bag.is_file() else bag.name
        reader = self._open(bag)
        try:
            poses = self._read_poses(bag, reader)
            mounts: dict[tuple[str, str], np.ndarray] = {}

            def mount(track: PoseTrack, sensor: str) -> np.ndarray:
                key = (track.child_frame_id, sensor)
                if key not in mounts:
                    T = poses.static.lookup(track.child_frame_id, sensor) if track.child_frame_id \
                        else None
                    if T is None:
                        if poses.has_tf_static and sensor and track.child_frame_id \
                                and sensor != track.child_frame_id:
                            warnings.warn(f"bag {bag}: /tf_static has no chain from '{sensor}' to "
                                          f"'{track.child_frame_id}'; using an identity mount",
                                          stacklevel=3)
                        T = np.eye(4)
                    mounts[key] = T
                return mounts[key]

            conns = [c for c in reader.connections if c.topic == self.points_topic]
            index = 0
            for k, (conn, t_bag, raw) in enumerate(reader.messages(connections=conns)):
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                    scan = pointcloud2_to_scan(msg, self.feature_names, allow_empty=self.skip_empty,
                                               drive=drive, index=index)
                except PointCloud2Error as e:
                    raise BagError(f"bag {bag}: message {k} on {self.points_topic} (t = {t_bag} ns): "
                                   f"{e}") from None
                except Exception as e:  # noqa: BLE001 - deserialisation errors of any kind
                    raise BagError(f"bag {bag}: cannot decode message {k} on {self.points_topic} "
                                   f"(t = {t_bag} ns): {e}") from None
                if len(scan) == 0:
                    self.skipped_empty += 1
                    continue
                if scan.stamp_ns == 0:
                    scan.stamp_ns = t_bag
                for track, attr in ((poses.coarse, "T_map_from_sensor_coarse"),
                                    (poses.gt, "T_map_from_sensor_gt")):
                    if track is None:
                        continue
                    T_map_from_base = track.at(scan.stamp_ns, self.max_pose_gap_ns)
                    if T_map_from_base is not None:
                        setattr(scan, attr, T_map_from_base @ mount(track, scan.frame_id))
                index += 1
                yield scan
        finally:
            reader.close()


def read_scans(paths: str | Path | Sequence[str | Path], cfg: DataConfig | None = None,
               **kwargs: Any) -> list[Scan]:
    """Every scan of the bags, with the topic names of ``cfg`` (default ``DataConfig()``)."""
    return list(BagReader.from_config(cfg or DataConfig(), paths, **kwargs))


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------
def _time(ts: Any, stamp_ns: int) -> Any:
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def _odometry(ts: Any, stamp_ns: int, T: np.ndarray, frame: str, child: str) -> Any:
    t = ts.types
    q = quaternion_from_matrix(T[:3, :3])
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        orientation=t["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                      w=float(q[3])))
    zero = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    return t[ODOMETRY](
        header=t["std_msgs/msg/Header"](stamp=_time(ts, stamp_ns), frame_id=frame),
        child_frame_id=child,
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)))


def _tf_static(ts: Any, stamp_ns: int, T: np.ndarray, parent: str, child: str) -> Any:
    t = ts.types
    q = quaternion_from_matrix(T[:3, :3])
    tf = t["geometry_msgs/msg/TransformStamped"](
        header=t["std_msgs/msg/Header"](stamp=_time(ts, stamp_ns), frame_id=parent),
        child_frame_id=child,
        transform=t["geometry_msgs/msg/Transform"](
            translation=t["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]),
                                                       z=float(T[2, 3])),
            rotation=t["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                       w=float(q[3]))))
    return t[TFMESSAGE](transforms=[tf])


def _latched_qos() -> list[Any]:
    """QoS of a static transform broadcaster: reliable, transient local, depth 1."""
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)
    zero = QosTime(0, 0)
    return [Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
                zero, zero, QosLiveliness.AUTOMATIC, zero, False)]


def write_drive_bag(path: str | Path, scans: Iterable[Scan],
                    coarse: Iterable[PoseSample | tuple[int, np.ndarray]] | None = None,
                    gt: Iterable[PoseSample | tuple[int, np.ndarray]] | None = None,
                    T_base_from_radar: np.ndarray | None = None, *,
                    storage: Literal["mcap", "sqlite3"] = "mcap",
                    points_topic: str = _DEFAULTS.points_topic,
                    coarse_topic: str = _DEFAULTS.coarse_topic,
                    gt_topic: str = _DEFAULTS.gt_topic,
                    tf_static_topic: str = TF_STATIC_TOPIC,
                    map_frame: str = "map", base_frame: str = "base_link",
                    radar_frame: str = "radar",
                    metadata: dict[str, Any] | None = None,
                    overwrite: bool = False, version: Literal[8, 9] = 8,
                    typestore: Any | None = None) -> Path:
    """Record one drive as a rosbag2 folder at ``path``; returns ``path``.

    ``scans`` (stamp-ordered; a generator is fine, nothing is held in memory) are written on
    ``points_topic`` in ``radar_frame`` (a scan's own ``frame_id`` must match it when set).
    ``coarse`` / ``gt`` are odometry samples ``(stamp_ns, T_map_from_base)``; when ``None`` they are
    derived from each scan's ``T_map_from_sensor_coarse`` / ``_gt`` at its stamp (through the mount),
    and a topic with no sample is not created. ``T_base_from_radar`` (default identity) goes to
    ``/tf_static``. ``metadata`` (JSON-serialisable) is written as ``<path>/direg_meta.json``.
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
    explicit = {name: sorted(((int(t), np.asarray(T, float)) for t, T in samples),
                             key=lambda r: r[0])
                for name, samples in (("coarse", coarse), ("gt", gt)) if samples is not None}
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
                    raise BagError(f"scan {scan.index} of drive '{scan.drive}' is in frame "
                                   f"'{scan.frame_id}', the bag's radar_frame is '{radar_frame}'")
                stamp = int(scan.stamp_ns)
                if stamp < last:
                    raise BagError(f"scans must be in stamp order: scan {scan.index} at {stamp} ns "
                                   f"follows {last} ns")
                if last < 0:  # the mount first, stamped no later than anything else in the bag
                    t_tf = min(stamp, pending[0][0]) if pending else stamp
                    c = conn("tf", tf_static_topic, TFMESSAGE, offered_qos_profiles=_latched_qos())
                    msg = _tf_static(ts, t_tf, T_mount, base_frame, radar_frame)
                    writer.write(c, t_tf, bytes(ts.serialize_cdr(msg, TFMESSAGE)))
                last = stamp
                while pending and pending[0][0] <= stamp:
                    t, _, key, T = heapq.heappop(pending)
                    write_odom(key, t, T)
                for key, T_sensor in (("coarse", scan.T_map_from_sensor_coarse),
                                      ("gt", scan.T_map_from_sensor_gt)):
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
