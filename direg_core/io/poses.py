"""Poses from recordings: quaternions, slerp, odometry tracks interpolated to a stamp, and the
static transform tree (``/tf_static``)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, NamedTuple

import numpy as np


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
    qa = np.asarray(q, dtype=np.float64)
    qa /= np.linalg.norm(qa)
    return -qa if qa[3] < 0 else qa


def matrix_from_quaternion(q: np.ndarray) -> np.ndarray:
    """3x3 rotation of a quaternion (x, y, z, w); normalised first (bags hold rounded ones)."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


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

    def __init__(
        self, samples: Iterable[PoseSample | tuple[int, np.ndarray]], child_frame_id: str = ""
    ) -> None:
        rows = sorted(
            ((int(t), np.asarray(T, dtype=np.float64)) for t, T in samples), key=lambda r: r[0]
        )
        self.child_frame_id = child_frame_id
        self.stamps_ns = np.array([t for t, _ in rows], dtype=np.int64)
        self.translations = np.array([T[:3, 3] for _, T in rows]).reshape(-1, 3)
        self.quaternions = np.array([quaternion_from_matrix(T[:3, :3]) for _, T in rows]).reshape(
            -1, 4
        )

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


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, w: float) -> np.ndarray:
    """Pose a fraction ``w`` of the way from ``T0`` to ``T1`` (linear translation, slerp)."""
    T = np.eye(4)
    q = slerp(quaternion_from_matrix(T0[:3, :3]), quaternion_from_matrix(T1[:3, :3]), float(w))
    T[:3, :3] = matrix_from_quaternion(q)
    T[:3, 3] = (1 - w) * T0[:3, 3] + w * T1[:3, 3]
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
