"""Stamp synchronisation without message_filters: pairing two topics, and poses at a stamp.

``StampSynchroniser`` pairs messages of two roles (``source`` / ``target``) whose stamps lie within
a slop, nearest stamp first, as ``message_filters.ApproximateTimeSynchronizer`` would for two
topics.
``PoseBuffer`` keeps a window of stamped poses (e.g. GNSS odometry) and interpolates one at a scan's
stamp. Both are plain Python (no rclpy), stamps in integer nanoseconds.
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np

from direg_core.io.poses import interpolate_pose

T = TypeVar("T")
ROLES = ("source", "target")


@dataclass
class SyncedPair(Generic[T]):
    """A matched pair and its stamps (ns)."""

    source: T
    target: T
    source_stamp_ns: int
    target_stamp_ns: int


class StampSynchroniser(Generic[T]):
    """Pair ``source`` and ``target`` messages whose stamps differ by at most ``slop_ns``.

    Each arriving message is matched with the nearest-stamped unmatched message of the other role
    within the slop. Once a pair is emitted, older messages of both roles are dropped (a later
    match for them would run backwards in time). Each queue holds at most ``queue_size`` messages,
    the oldest dropped first; ``dropped`` counts every message that left without a partner.
    A stamp more than ``reset_after_ns`` older than the newest of its own role (a bag looping, a
    clock reset) clears both queues; the two topics may lag each other by any amount.
    """

    def __init__(self, slop_ns: int, queue_size: int = 10, reset_after_ns: int = 1_000_000_000):
        if slop_ns < 0 or queue_size < 1:
            raise ValueError(
                f"slop_ns must be >= 0 and queue_size >= 1, got {slop_ns}, {queue_size}"
            )
        self.slop_ns = int(slop_ns)
        self.queue_size = int(queue_size)
        self.reset_after_ns = int(reset_after_ns)
        self._queues: dict[str, deque[tuple[int, T]]] = {r: deque() for r in ROLES}
        self._newest_ns: dict[str, int] = {}
        self.dropped = 0
        self.resets = 0

    def pending(self, role: str) -> int:
        """Unmatched messages waiting in one role's queue."""
        return len(self._queues[role])

    def reset(self) -> None:
        """Forget every waiting message (counted as dropped)."""
        self.dropped += sum(len(q) for q in self._queues.values())
        for q in self._queues.values():
            q.clear()
        self._newest_ns.clear()

    def add(self, role: str, stamp_ns: int, item: T) -> SyncedPair[T] | None:
        """Add one message; return the pair it completes, if any."""
        if role not in ROLES:
            raise ValueError(f"role {role!r} is not one of {ROLES}")
        stamp_ns = int(stamp_ns)
        newest = self._newest_ns.get(role)
        if newest is not None and stamp_ns < newest - self.reset_after_ns:
            self.resets += 1
            self.reset()
        self._newest_ns[role] = max(stamp_ns, self._newest_ns.get(role, stamp_ns))
        other = self._queues[ROLES[1 - ROLES.index(role)]]
        best = min(range(len(other)), key=lambda i: abs(other[i][0] - stamp_ns), default=None)
        if best is not None and abs(other[best][0] - stamp_ns) <= self.slop_ns:
            other_stamp, other_item = other[best]
            for _ in range(best + 1):  # the partner and everything older than it
                other.popleft()
            self.dropped += best
            own = self._queues[role]
            while own and own[0][0] <= stamp_ns:
                own.popleft()
                self.dropped += 1
            if role == "source":
                return SyncedPair(item, other_item, stamp_ns, other_stamp)
            return SyncedPair(other_item, item, other_stamp, stamp_ns)
        queue = self._queues[role]
        bisect.insort(queue, (stamp_ns, item), key=lambda e: e[0])
        while len(queue) > self.queue_size:
            queue.popleft()
            self.dropped += 1
        return None


class PoseBuffer:
    """Stamped ``T_map_from_child`` poses, interpolated at a query stamp.

    Translation is interpolated linearly and rotation by slerp between the two poses that bracket
    the stamp; a stamp outside the buffer takes the nearest pose if it lies within ``max_gap_ns``.
    """

    def __init__(self, max_gap_ns: int, capacity: int = 2000):
        self.max_gap_ns = int(max_gap_ns)
        self._stamps: deque[int] = deque(maxlen=capacity)
        self._poses: deque[np.ndarray] = deque(maxlen=capacity)

    def __len__(self) -> int:
        return len(self._stamps)

    def add(self, stamp_ns: int, T_map_from_child: np.ndarray) -> None:
        """Add a pose; one older than the newest (a bag restart) clears the buffer first."""
        if self._stamps and stamp_ns < self._stamps[-1]:
            self._stamps.clear()
            self._poses.clear()
        if self._stamps and stamp_ns == self._stamps[-1]:
            self._poses[-1] = np.asarray(T_map_from_child, float)
            return
        self._stamps.append(int(stamp_ns))
        self._poses.append(np.asarray(T_map_from_child, float))

    def awaits(self, stamp_ns: int) -> bool:
        """Whether a pose at or after ``stamp_ns`` may still come: the newest is before it but
        within ``max_gap_ns`` (a live stream). An empty buffer or a stream that stopped awaits
        nothing, so a caller waiting on this does not stall every scan through an outage."""
        return bool(self._stamps) and 0 < stamp_ns - self._stamps[-1] <= self.max_gap_ns

    def pose_at(self, stamp_ns: int) -> np.ndarray | None:
        """The pose at ``stamp_ns``, or None when no pose lies close enough in time."""
        if not self._stamps:
            return None
        stamps = list(self._stamps)
        i = bisect.bisect_left(stamps, stamp_ns)
        if i < len(stamps) and stamps[i] == stamp_ns:
            return self._poses[i].copy()
        if 0 < i < len(stamps):
            t0, t1 = stamps[i - 1], stamps[i]
            if (
                t1 - t0 <= 2 * self.max_gap_ns
                or min(stamp_ns - t0, t1 - stamp_ns) <= self.max_gap_ns
            ):
                return interpolate_pose(
                    self._poses[i - 1], self._poses[i], (stamp_ns - t0) / (t1 - t0)
                )
        j = 0 if i == 0 else len(stamps) - 1
        if abs(stamps[j] - stamp_ns) <= self.max_gap_ns:
            return self._poses[j].copy()
        return None


def stamp_ns(stamp: Any) -> int:
    """Nanoseconds of a builtin_interfaces/Time (rclpy or rosbags message)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
