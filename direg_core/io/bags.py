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

import difflib
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from direg_core.cloud import Scan
from direg_core.config import DataConfig
from direg_core.errors import PointCloud2Error
from direg_core.io.bag_messages import BagError, Recording, TopicSummary, open_recording
from direg_core.io.pointcloud2 import pointcloud2_to_scan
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


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------
@dataclass
class DrivePoses:
    """What a bag says about where its sensor was: the two tracks and the static tree."""

    coarse: PoseTrack | None
    gt: PoseTrack | None
    static: StaticTransforms
    has_tf_static: bool


@dataclass
class RecordingReport:
    """What reading one recording gave: scans kept, messages skipped by reason, and a status.

    ``status``: ``ok``; ``partial`` (damaged: the scans before the damage are kept, ``reason``
    says where); ``skipped`` (nothing usable: unreadable, or a topic missing; ``reason`` names
    the topics it has and the closest name).
    """

    path: str
    drive: str
    status: str = "ok"
    reason: str = ""
    scans: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    without_coarse_pose: int = 0  # kept, but no GNSS pose within max_pose_gap_s: never mined

    def skip(self, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1

    def as_record(self) -> dict[str, Any]:
        return asdict(self)


# PointCloud2Error messages -> the reasons a report counts skipped messages by (first match).
_CLOUD_REASONS = (
    ("has no '", "missing_field"),
    ("has no field for feature", "missing_field"),
    ("bytes", "data_size"),
    ("row_step", "data_size"),
    ("lay out", "data_size"),
)


def cloud_skip_reason(error: PointCloud2Error) -> str:
    """The report's reason for a message ``pointcloud2_to_scan`` refused."""
    text = str(error)
    return next((r for key, r in _CLOUD_REASONS if key in text), "bad_layout")


def drive_name(bag: Path) -> str:
    """A bag's drive name: the folder's name for rosbag2 folders, the file's stem otherwise."""
    return bag.stem if bag.is_file() else bag.name


def _closest(name: str, names: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, list(names), n=1, cutoff=0.3)
    return f"; closest: '{close[0]}'" if close else ""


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
    identity mount (``/tf_static``).

    A fleet's recordings are imperfect, so by default nothing stops a read: a malformed message
    is skipped and counted by reason, a damaged recording gives the scans before the damage
    (status ``partial``), and a recording without the points topic (or, with ``require_coarse``,
    without the coarse-pose topic) or that cannot be opened is skipped. ``reports`` holds one
    ``RecordingReport`` per bag read. ``strict=True`` raises ``BagError`` at the first of these.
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
        strict: bool = False,
        require_coarse: bool = False,
    ) -> None:
        """``max_pose_gap_s``: odometry samples further apart than this are not interpolated
        across (a GNSS outage must not become a straight-line pose). ``skip_empty``: scans with no
        finite point are skipped (counted as ``empty`` / ``no_finite_points``) even when
        ``strict``."""
        self.bags = find_bags(paths)
        self.points_topic = points_topic
        self.coarse_topic = coarse_topic
        self.gt_topic = gt_topic
        self.tf_static_topic = tf_static_topic
        self.feature_names = None if feature_names is None else tuple(feature_names)
        self.max_pose_gap_ns = int(max_pose_gap_s * 1e9)
        self.skip_empty = skip_empty
        self.strict = strict
        self.require_coarse = require_coarse
        self.reports: dict[str, RecordingReport] = {}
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

    @property
    def skipped_empty(self) -> int:
        """Scans skipped for having no finite point, over the bags read so far."""
        return sum(r.skipped.get("no_finite_points", 0) for r in self.reports.values())

    # -- summaries ------------------------------------------------------------------------
    def bag_topics(self, bag: Path) -> dict[str, TopicSummary]:
        """Topics of one bag: name -> (msgtype, msgcount)."""
        if bag not in self._topics:
            rec = open_recording(bag)
            try:
                self._topics[bag] = dict(rec.topics)
            finally:
                rec.close()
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
        """Number of points messages over all bags (empty scans included); a bag that would be
        skipped counts 0 (``strict``: raises, naming it)."""
        total = 0
        for bag in self.bags:
            try:
                topics = self.bag_topics(bag)
                problem = self.missing_topics(bag, topics)
                if problem:
                    raise BagError(problem)
            except BagError:
                if self.strict:
                    raise
                continue
            total += topics[self.points_topic].msgcount
        return total

    def missing_topics(self, bag: Path, topics: dict[str, TopicSummary]) -> str | None:
        """Why ``bag`` cannot give scans (a topic missing or of the wrong type), else None."""
        have = ", ".join(f"{n} ({s.msgtype})" for n, s in sorted(topics.items())) or "none"
        wanted = [("points", self.points_topic, POINTCLOUD2, "data.points_topic")]
        if self.require_coarse and self.coarse_topic:
            wanted.append(("coarse-pose", self.coarse_topic, ODOMETRY, "data.coarse_topic"))
        for what, topic, msgtype, option in wanted:
            s = topics.get(topic)
            if s is None:
                return (
                    f"bag {bag} has no {what} topic '{topic}'{_closest(topic, list(topics))} "
                    f"(topics: {have}); set {option}"
                )
            if s.msgtype != msgtype:
                return f"bag {bag}: topic '{topic}' holds {s.msgtype}, not {msgtype}; set {option}"
        return None

    # -- poses ------------------------------------------------------------------------------
    def _read_poses(self, bag: Path, rec: Recording, report: RecordingReport) -> DrivePoses:
        wanted = {t for t in (self.coarse_topic, self.gt_topic, self.tf_static_topic) if t}
        samples: dict[str, list[PoseSample]] = {}
        child: dict[str, str] = {}
        static = StaticTransforms()
        has_tf = False
        for m in rec.messages(wanted):
            expected = TFMESSAGE if m.topic == self.tf_static_topic else ODOMETRY
            if m.msgtype != expected:
                if m.topic == self.tf_static_topic:
                    continue  # an unrelated topic of that name: no mount, as without one
                raise BagError(f"bag {bag}: topic '{m.topic}' holds {m.msgtype}, not {ODOMETRY}")
            try:
                msg = rec.deserialize(m.raw, m.msgtype)
            except Exception as e:  # noqa: BLE001 - rosbags raises several types; name the place
                if self.strict:
                    raise BagError(
                        f"bag {bag}: cannot decode a {m.msgtype} on {m.topic} at {m.t_bag} ns: {e}"
                    ) from None
                report.skip(f"undecodable_{'tf' if expected == TFMESSAGE else 'odometry'}")
                continue
            if expected == TFMESSAGE:
                has_tf = True
                for tf in msg.transforms:
                    static.add(
                        tf.header.frame_id,
                        tf.child_frame_id,
                        _transform_matrix(tf.transform.translation, tf.transform.rotation),
                    )
            else:
                p = msg.pose.pose
                T = _transform_matrix(p.position, p.orientation)
                samples.setdefault(m.topic, []).append(
                    PoseSample(_stamp_ns(msg.header, m.t_bag), T)
                )
                child.setdefault(m.topic, msg.child_frame_id)

        def track(topic: str | None) -> PoseTrack | None:
            if not topic or topic not in samples:
                return None
            return PoseTrack(samples[topic], child.get(topic, ""))

        return DrivePoses(track(self.coarse_topic), track(self.gt_topic), static, has_tf)

    def read_poses(self, bag: str | Path) -> DrivePoses:
        """The odometry tracks and static transforms of one bag."""
        bag = Path(bag)
        rec = open_recording(bag)
        try:
            return self._read_poses(bag, rec, RecordingReport(str(bag), drive_name(bag)))
        finally:
            rec.close()

    # -- scans --------------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Scan]:
        self.reports = {}
        for bag in self.bags:
            yield from self.read_drive(bag)

    def _give_up(self, report: RecordingReport, why: str) -> None:
        if self.strict:
            raise BagError(why)
        report.status, report.reason = "skipped", why

    def read_drive(self, bag: str | Path) -> Iterator[Scan]:
        """The scans of one bag, in bag-time order, with interpolated sensor poses; what was
        kept and skipped goes to ``reports[str(bag)]``."""
        bag = Path(bag)
        report = self.reports[str(bag)] = RecordingReport(str(bag), drive_name(bag))
        try:
            rec = open_recording(bag)
        except BagError as e:
            self._give_up(report, str(e))
            return
        try:
            self._topics[bag] = dict(rec.topics)
            problem = self.missing_topics(bag, rec.topics)
            if problem:
                self._give_up(report, problem)
                return
            yield from self._scans(bag, rec, report)
            if rec.damage:
                if self.strict:
                    raise BagError(f"bag {bag} is damaged: {rec.damage}")
                report.status, report.reason = "partial", rec.damage
        except BagError as e:  # a topic of the wrong type met while reading
            self._give_up(report, str(e))
        finally:
            rec.close()

    def _scans(self, bag: Path, rec: Recording, report: RecordingReport) -> Iterator[Scan]:
        poses = self._read_poses(bag, rec, report)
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
                            stacklevel=4,
                        )
                    T = np.eye(4)
                mounts[key] = T
            return mounts[key]

        drive, index = drive_name(bag), 0
        for k, m in enumerate(rec.messages({self.points_topic})):
            try:
                msg = rec.deserialize(m.raw, m.msgtype)
                scan = pointcloud2_to_scan(
                    msg, self.feature_names, allow_empty=True, drive=drive, index=index
                )
            except PointCloud2Error as e:
                if self.strict:
                    raise BagError(
                        f"bag {bag}: message {k} on {self.points_topic} (t = {m.t_bag} ns): {e}"
                    ) from None
                report.skip(cloud_skip_reason(e))
                continue
            except Exception as e:  # noqa: BLE001 - deserialisation errors of any kind
                if self.strict:
                    raise BagError(
                        f"bag {bag}: cannot decode message {k} on {self.points_topic} "
                        f"(t = {m.t_bag} ns): {e}"
                    ) from None
                report.skip("undecodable")
                continue
            if len(scan) == 0:
                if not self.skip_empty:
                    raise BagError(
                        f"bag {bag}: message {k} on {self.points_topic} (t = {m.t_bag} ns): "
                        "no finite points"
                    )
                report.skip("no_finite_points")
                continue
            if scan.stamp_ns == 0:
                scan.stamp_ns = m.t_bag
            for track, attr in (
                (poses.coarse, "T_map_from_sensor_coarse"),
                (poses.gt, "T_map_from_sensor_gt"),
            ):
                if track is None:
                    continue
                T_map_from_base = track.at(scan.stamp_ns, self.max_pose_gap_ns)
                if T_map_from_base is not None:
                    setattr(scan, attr, T_map_from_base @ mount(track, scan.frame_id))
            report.without_coarse_pose += scan.T_map_from_sensor_coarse is None
            report.scans += 1
            index += 1
            yield scan


def format_reports(reports: Iterable[RecordingReport], only_problems: bool = False) -> str:
    """One line per recording: status, scans kept, messages skipped by reason, why."""
    lines = []
    for r in reports:
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(r.skipped.items()))
        if only_problems and r.status == "ok" and not skipped:
            continue
        line = f"{r.drive}: {r.status}, {r.scans} scans"
        if skipped:
            line += f", skipped messages: {skipped}"
        if r.reason:
            line += f" ({r.reason})"
        lines.append(line)
    return "\n".join(lines)


def read_scans(
    paths: str | Path | Sequence[str | Path], cfg: DataConfig | None = None, **kwargs: Any
) -> list[Scan]:
    """Every scan of the bags, with the topic names of ``cfg`` (default ``DataConfig()``);
    ``kwargs`` go to ``BagReader`` (``strict=True`` raises at the first bad message)."""
    return list(BagReader.from_config(cfg or DataConfig(), paths, **kwargs))
