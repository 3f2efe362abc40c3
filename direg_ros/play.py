"""``direg play BAG...``: publish a recording's topics through rclpy, like ``ros2 bag play``.

The ``ros2 bag`` CLI is not installable from the PyPI wheels, so this plays rosbag2 (MCAP, sqlite3)
and rosbag1 recordings with rosbags: messages go out in stamp (log time) order, as their recorded
CDR bytes (``Publisher.publish(bytes)``: no decode, any type whose Python message class is
installed), at a rate factor, optionally with ``/clock``, after waiting for subscribers. Several
bags play one after the other, or merged by stamp with ``--merge``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from direg_core.errors import DiregInputError

# Topics whose publishers must be transient-local (late joiners get them), as their recorders offer.
LATCHED_TOPICS = ("/tf_static",)


@dataclass
class PlayStats:
    """What one ``play`` published."""

    published: dict[str, int] = field(default_factory=dict)
    skipped_types: dict[str, str] = field(default_factory=dict)
    clock_messages: int = 0
    wall_s: float = 0.0
    bag_s: float = 0.0

    @property
    def total(self) -> int:
        return sum(self.published.values())


def add_play_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``direg play`` (``direg play ARGS`` hands ARGS to ``main``)."""
    parser.add_argument(
        "bags",
        nargs="+",
        type=Path,
        help="rosbag2 folders or files (.mcap, .db3) or rosbag1 .bag files",
    )
    parser.add_argument(
        "--rate",
        type=float,
        default=1.0,
        help="playback rate factor (2: twice as fast; 0: as fast as possible)",
    )
    parser.add_argument(
        "--topics",
        nargs="+",
        default=None,
        metavar="TOPIC",
        help="play only these topics (default: all)",
    )
    parser.add_argument(
        "--remap",
        action="append",
        default=[],
        metavar="FROM:=TO",
        help="publish topic FROM as TO (repeatable)",
    )
    parser.add_argument(
        "--clock",
        action="store_true",
        help="publish /clock (rosgraph_msgs/Clock) from the bag time",
    )
    parser.add_argument(
        "--clock-rate",
        type=float,
        default=100.0,
        help="/clock messages per second of wall time while waiting (default 100)",
    )
    parser.add_argument(
        "--qos",
        choices=("reliable", "sensor_data"),
        default="reliable",
        help="publisher reliability; reliable (default, as ros2 bag play) also "
        "feeds best-effort subscribers, sensor_data never blocks on a slow one",
    )
    parser.add_argument("--depth", type=int, default=100, help="publisher queue depth")
    parser.add_argument(
        "--wait-for",
        nargs="+",
        default=None,
        metavar="TOPIC",
        help="wait until each of these (remapped) topics has a subscriber "
        "(default: until any played topic has one)",
    )
    parser.add_argument("--no-wait", action="store_true", help="start at once")
    parser.add_argument(
        "--wait-timeout",
        type=float,
        default=30.0,
        help="give up waiting after this many seconds and play anyway",
    )
    parser.add_argument(
        "--settle",
        type=float,
        default=0.5,
        help="seconds between subscribers appearing and the first message "
        "(lets the other topics' subscribers match too)",
    )
    parser.add_argument(
        "--merge",
        action="store_true",
        help="merge several bags by stamp (default: one after the other)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def message_class(msgtype: str) -> Any:
    """The rclpy class of ``pkg/msg/Type``; None where that package is not installed."""
    parts = msgtype.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    try:
        return getattr(importlib.import_module(f"{parts[0]}.{parts[1]}"), parts[2])
    except (ImportError, AttributeError, IndexError):
        return None


def parse_remaps(remaps: Sequence[str]) -> dict[str, str]:
    """``['/a:=/b']`` -> ``{'/a': '/b'}``."""
    out: dict[str, str] = {}
    for r in remaps:
        if ":=" not in r:
            raise DiregInputError(f"--remap {r!r} must look like FROM:=TO")
        a, b = r.split(":=", 1)
        out[a] = b
    return out


def _bag_messages(
    paths: Sequence[Path], topics: Sequence[str] | None
) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, msgtype, log time ns, CDR bytes) in stamp order over ``paths``, read together."""
    reader = _open(paths)
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, t_ns, raw in reader.messages(connections=conns):
            data = raw if reader.is2 else reader.typestore.ros1_to_cdr(raw, conn.msgtype)
            yield conn.topic, conn.msgtype, int(t_ns), bytes(data)
    finally:
        reader.close()


def _open(paths: Sequence[Path]) -> Any:
    """An open rosbags ``AnyReader``; missing or unreadable bags raise ``DiregInputError``."""
    from rosbags.highlevel import AnyReader

    missing = [p for p in paths if not Path(p).exists()]
    if missing:
        raise DiregInputError(f"bag(s) not found: {', '.join(map(str, missing))}")
    try:
        reader = AnyReader([Path(p) for p in paths])
        reader.open()
    except Exception as e:  # rosbags raises its own error types per storage
        raise DiregInputError(f"cannot open {', '.join(map(str, paths))}: {e}") from None
    return reader


def bag_topics(paths: Sequence[Path]) -> dict[str, str]:
    """``{topic: msgtype}`` of some bags."""
    reader = _open(paths)
    try:
        return {c.topic: c.msgtype for c in reader.connections}
    finally:
        reader.close()


class BagPlayer:
    """Publishes bags on an rclpy node (the caller owns rclpy's init / shutdown)."""

    def __init__(self, node: Any, args: argparse.Namespace) -> None:
        from rclpy.qos import (
            DurabilityPolicy,
            QoSProfile,
            ReliabilityPolicy,
            qos_profile_sensor_data,
        )

        self.node = node
        self.args = args
        self.remaps = parse_remaps(args.remap)
        self._pubs: dict[str, Any] = {}
        self.stats = PlayStats()
        reliable = args.qos == "reliable"
        self._qos = QoSProfile(
            depth=args.depth,
            reliability=ReliabilityPolicy.RELIABLE
            if reliable
            else qos_profile_sensor_data.reliability,
        )
        self._latched = QoSProfile(
            depth=max(args.depth, 1),
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        self._clock_pub = None
        if args.clock:
            from rosgraph_msgs.msg import Clock

            self._clock_cls = Clock
            self._clock_pub = node.create_publisher(Clock, "/clock", 10)
        self._last_clock_wall = 0.0

    def _publisher(self, topic: str, msgtype: str) -> Any:
        if topic in self._pubs:
            return self._pubs[topic]
        cls = message_class(msgtype)
        pub = None
        if cls is None:
            self.stats.skipped_types[topic] = msgtype
            self.node.get_logger().warning(
                f"{topic}: message type {msgtype} is not installed here: not played"
            )
        else:
            out = self.remaps.get(topic, topic)
            pub = self.node.create_publisher(
                cls, out, self._latched if topic in LATCHED_TOPICS else self._qos
            )
        self._pubs[topic] = pub
        return pub

    def prepare(self, paths: Sequence[Path]) -> list[str]:
        """Create every publisher up front (so subscribers can match); return the topics."""
        topics = bag_topics(paths)
        if self.args.topics is not None:
            unknown = [t for t in self.args.topics if t not in topics]
            if unknown:
                raise DiregInputError(
                    f"topic(s) {unknown} are not in the bag(s) (they hold {sorted(topics)})"
                )
        played = [t for t in topics if self.args.topics is None or t in self.args.topics]
        for t in played:
            self._publisher(t, topics[t])
        return [self.remaps.get(t, t) for t, p in self._pubs.items() if p is not None]

    def wait_for_subscribers(self, topics: Sequence[str]) -> bool:
        """Block until the wanted topics have subscribers (or the timeout); True if they do."""
        if self.args.no_wait:
            return True
        by_name = {self.remaps.get(t, t): p for t, p in self._pubs.items() if p is not None}
        wanted = self.args.wait_for
        if wanted:
            unknown = [t for t in wanted if t not in by_name]
            if unknown:
                raise DiregInputError(
                    f"--wait-for topic(s) {unknown} are not played (played: {sorted(by_name)})"
                )
        deadline = time.monotonic() + self.args.wait_timeout
        while time.monotonic() < deadline:
            counts = {t: p.get_subscription_count() for t, p in by_name.items()}
            ready = all(counts[t] > 0 for t in wanted) if wanted else any(counts.values())
            if ready:
                time.sleep(self.args.settle)
                return True
            time.sleep(0.05)
        self.node.get_logger().warning(
            f"no subscriber after {self.args.wait_timeout} s "
            f"(waited for {wanted or 'any topic'}): playing anyway"
        )
        return False

    def _publish_clock(self, bag_ns: int) -> None:
        if self._clock_pub is None:
            return
        from builtin_interfaces.msg import Time

        self._clock_pub.publish(
            self._clock_cls(clock=Time(sec=bag_ns // 1_000_000_000, nanosec=bag_ns % 1_000_000_000))
        )
        self.stats.clock_messages += 1
        self._last_clock_wall = time.monotonic()

    def _sleep_until(self, wall_target: float, bag_at: Any) -> None:
        """Sleep to ``wall_target``, publishing /clock at ``clock_rate`` meanwhile."""
        while True:
            now = time.monotonic()
            if now >= wall_target:
                return
            step = wall_target - now
            if self._clock_pub is not None and self.args.clock_rate > 0:
                period = 1.0 / self.args.clock_rate
                if now - self._last_clock_wall >= period:
                    self._publish_clock(bag_at(now))
                step = min(step, period)
            time.sleep(step)

    def play(self, paths: Sequence[Path]) -> PlayStats:
        """Publish ``paths`` (sequentially, or merged with ``--merge``) and return the counts."""
        groups = [list(paths)] if self.args.merge else [[p] for p in paths]
        t_start = time.monotonic()
        rate = self.args.rate
        for group in groups:
            first_bag: int | None = None
            wall0 = time.monotonic()
            last_bag = 0
            for topic, msgtype, t_ns, raw in _bag_messages(group, self.args.topics):
                pub = self._publisher(topic, msgtype)
                if first_bag is None:
                    first_bag = t_ns
                if rate > 0:
                    target = wall0 + (t_ns - first_bag) * 1e-9 / rate
                    fb = first_bag
                    self._sleep_until(
                        target, lambda now, fb=fb, w0=wall0: fb + int((now - w0) * rate * 1e9)
                    )
                self._publish_clock(t_ns)
                if pub is not None:
                    pub.publish(raw)
                    self.stats.published[topic] = self.stats.published.get(topic, 0) + 1
                last_bag = t_ns
            if first_bag is not None:
                self.stats.bag_s += (last_bag - first_bag) * 1e-9
        self.stats.wall_s = time.monotonic() - t_start
        return self.stats


def run_play(args: argparse.Namespace) -> int:
    """``direg play``: init rclpy, wait, play, shut down. Returns the exit code."""
    import rclpy

    if args.rate < 0:
        raise DiregInputError(f"--rate must be >= 0, got {args.rate}")
    rclpy.init(args=["direg_play"])  # not sys.argv: `--remap a:=b` is ours, not an rcl rule
    try:
        node = rclpy.create_node("direg_play")
        player = BagPlayer(node, args)
        topics = player.prepare(args.bags)
        if not args.quiet:
            print(f"direg play: {len(topics)} topic(s): {', '.join(topics)}", flush=True)
        player.wait_for_subscribers(topics)
        stats = player.play(args.bags)
        if not args.quiet:
            counts = ", ".join(f"{t} {n}" for t, n in stats.published.items())
            print(
                f"direg play: published {stats.total} messages ({counts}) of {stats.bag_s:.1f} s "
                f"of recording in {stats.wall_s:.1f} s",
                flush=True,
            )
        # Give reliable subscribers time to take the last messages before the writers go away.
        time.sleep(0.5)
        node.destroy_node()
    except KeyboardInterrupt:
        return 130
    finally:
        if rclpy.ok():
            rclpy.shutdown()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Standalone entry point (``ros2 run direg_ros play BAG...``)."""
    parser = argparse.ArgumentParser(prog="direg play", description=__doc__.split("\n\n")[0])
    add_play_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run_play(args)
    except DiregInputError as e:
        print(f"direg play: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
