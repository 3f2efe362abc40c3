"""ROS 2 (and ROS 1) bags <-> Scans, through rosbags: no ROS install needed.

Reading: ``BagReader`` takes any number of bags (rosbag2 folders, bare ``.mcap`` / ``.db3`` files,
ROS 1 ``.bag`` files, or folders holding such bags). Each bag is one drive. Per scan on the points
topic it yields a ``Scan`` with ``header.stamp``, frame, points and features, and the coarse (GNSS)
and ground-truth poses of the *sensor*: the nav_msgs/Odometry poses of the vehicle, interpolated to
the scan stamp, composed with the sensor mount from ``/tf_static``
(``T_map_from_sensor = T_map_from_base(t) @ T_base_from_sensor``; identity when no mount is
recorded).

Writing is ``direg_core.io.bag_writer.write_drive_bag``; pose maths is ``direg_core.io.poses``.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from direg_core.cloud import Scan
from direg_core.config import DataConfig
from direg_core.errors import DiregInputError, PointCloud2Error
from direg_core.io.pointcloud2 import default_typestore, pointcloud2_to_scan
from direg_core.io.poses import (
    PoseSample,
    PoseTrack,
    StaticTransforms,
    _stamp_ns,
    _transform_matrix,
)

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
        inside = [
            q
            for q in sorted(p.rglob("*"))
            if q.suffix in BAG_SUFFIXES and q.is_file() and not any(d in q.parents for d in found)
        ]
        if not found and not inside:
            raise BagError(
                f"{p} is neither a bag nor a folder holding bags (no metadata.yaml, "
                f"{', '.join(BAG_SUFFIXES)})"
            )
        out.extend(sorted(found + inside))
    return out


class BagReader:
    """Scans from any number of bags, one drive per bag, in bag then time order.

    ``topics()`` and ``len()`` summarise without decoding; iterating yields ``Scan`` objects with
    ``drive`` = the bag's name and ``index`` = the scan's position in its drive. Nothing stays
    open between iterations. Topics missing from a bag give ``None`` poses (coarse, GT) or an
    identity mount (``/tf_static``); a missing points topic is an error.
    """

    def __init__(
        self,
        paths: str | Path | Sequence[str | Path],
        *,
        points_topic: str = _DEFAULTS.points_topic,
        coarse_topic: str | None = _DEFAULTS.coarse_topic,
        gt_topic: str | None = _DEFAULTS.gt_topic,
        tf_static_topic: str | None = TF_STATIC_TOPIC,
        feature_names: Sequence[str] | None = None,
        max_pose_gap_s: float = _DEFAULTS.max_pose_gap_s,
        skip_empty: bool = True,
    ) -> None:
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
    def from_config(
        cls, cfg: DataConfig, paths: str | Path | Sequence[str | Path] | None = None, **kwargs: Any
    ) -> BagReader:
        """A reader on ``paths`` (default ``cfg.paths``) with the topics and pose gap of ``cfg``."""
        return cls(
            paths if paths is not None else cfg.paths,
            points_topic=cfg.points_topic,
            coarse_topic=cfg.coarse_topic,
            gt_topic=cfg.gt_topic,
            tf_static_topic=cfg.tf_static_topic,
            max_pose_gap_s=cfg.max_pose_gap_s,
            **kwargs,
        )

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
                self._topics[bag] = {
                    name: TopicSummary(info.msgtype or "", int(info.msgcount))
                    for name, info in reader.topics.items()
                }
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
            raise BagError(
                f"bag {bag} has no topic '{self.points_topic}' (topics: "
                f"{', '.join(sorted(topics)) or 'none'}); set data.points_topic"
            )
        if s.msgtype != POINTCLOUD2:
            raise BagError(
                f"bag {bag}: topic '{self.points_topic}' holds {s.msgtype}, not {POINTCLOUD2}"
            )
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
                raise BagError(
                    f"bag {bag}: cannot decode a {conn.msgtype} on {conn.topic} at {t_bag} ns: {e}"
                ) from None
            if conn.topic == self.tf_static_topic:
                if conn.msgtype != TFMESSAGE:
                    continue
                has_tf = True
                for tf in msg.transforms:
                    static.add(
                        tf.header.frame_id,
                        tf.child_frame_id,
                        _transform_matrix(tf.transform.translation, tf.transform.rotation),
                    )
            elif conn.msgtype == ODOMETRY:
                p = msg.pose.pose
                T = _transform_matrix(p.position, p.orientation)
                samples.setdefault(conn.topic, []).append(
                    PoseSample(_stamp_ns(msg.header, t_bag), T)
                )
                child.setdefault(conn.topic, msg.child_frame_id)
            else:
                raise BagError(
                    f"bag {bag}: topic '{conn.topic}' holds {conn.msgtype}, not {ODOMETRY}"
                )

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
                    T = (
                        poses.static.lookup(track.child_frame_id, sensor)
                        if track.child_frame_id
                        else None
                    )
                    if T is None:
                        if (
                            poses.has_tf_static
                            and sensor
                            and track.child_frame_id
                            and sensor != track.child_frame_id
                        ):
                            warnings.warn(
                                f"bag {bag}: /tf_static has no chain from '{sensor}' to "
                                f"'{track.child_frame_id}'; using an identity mount",
                                stacklevel=3,
                            )
                        T = np.eye(4)
                    mounts[key] = T
                return mounts[key]

            conns = [c for c in reader.connections if c.topic == self.points_topic]
            index = 0
            for k, (conn, t_bag, raw) in enumerate(reader.messages(connections=conns)):
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                    scan = pointcloud2_to_scan(
                        msg,
                        self.feature_names,
                        allow_empty=self.skip_empty,
                        drive=drive,
                        index=index,
                    )
                except PointCloud2Error as e:
                    raise BagError(
                        f"bag {bag}: message {k} on {self.points_topic} (t = {t_bag} ns): {e}"
                    ) from None
                except Exception as e:  # noqa: BLE001 - deserialisation errors of any kind
                    raise BagError(
                        f"bag {bag}: cannot decode message {k} on {self.points_topic} "
                        f"(t = {t_bag} ns): {e}"
                    ) from None
                if len(scan) == 0:
                    self.skipped_empty += 1
                    continue
                if scan.stamp_ns == 0:
                    scan.stamp_ns = t_bag
                for track, attr in (
                    (poses.coarse, "T_map_from_sensor_coarse"),
                    (poses.gt, "T_map_from_sensor_gt"),
                ):
                    if track is None:
                        continue
                    T_map_from_base = track.at(scan.stamp_ns, self.max_pose_gap_ns)
                    if T_map_from_base is not None:
                        setattr(scan, attr, T_map_from_base @ mount(track, scan.frame_id))
                index += 1
                yield scan
        finally:
            reader.close()


def read_scans(
    paths: str | Path | Sequence[str | Path], cfg: DataConfig | None = None, **kwargs: Any
) -> list[Scan]:
    """Every scan of the bags, with the topic names of ``cfg`` (default ``DataConfig()``)."""
    return list(BagReader.from_config(cfg or DataConfig(), paths, **kwargs))
