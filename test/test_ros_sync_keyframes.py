"""Unit tests of the stamp synchroniser, the pose buffer and keyframe selection (no DDS)."""

from __future__ import annotations

import numpy as np
import pytest

from direg_core.cloud import Scan
from direg_core.io.poses import interpolate_pose
from direg_core.transforms import invert, se2, yaw_of
from direg_ros.keyframes import KeyframeTracker, motion_exceeds
from direg_ros.sync import PoseBuffer, StampSynchroniser

MS = 1_000_000


def test_synchroniser_pairs_nearest_within_slop() -> None:
    s: StampSynchroniser[str] = StampSynchroniser(slop_ns=20 * MS, queue_size=5)
    assert s.add("source", 100 * MS, "s100") is None
    assert s.add("source", 200 * MS, "s200") is None
    pair = s.add("target", 205 * MS, "t205")
    assert pair is not None and (pair.source, pair.target) == ("s200", "t205")
    assert (pair.source_stamp_ns, pair.target_stamp_ns) == (200 * MS, 205 * MS)
    # s100 was older than the match: dropped, never paired later.
    assert s.pending("source") == 0 and s.dropped == 1
    assert s.add("target", 300 * MS, "t300") is None  # nothing within slop
    pair = s.add("source", 290 * MS, "s290")
    assert pair is not None and (pair.source, pair.target) == ("s290", "t300")


def test_synchroniser_respects_slop_and_queue_bound() -> None:
    s: StampSynchroniser[int] = StampSynchroniser(slop_ns=10 * MS, queue_size=3)
    for k in range(6):
        assert s.add("source", k * 100 * MS, k) is None
    assert s.pending("source") == 3 and s.dropped == 3
    assert s.add("target", 311 * MS, 0) is None  # 11 ms > 10 ms slop
    assert s.add("target", 409 * MS, 1).source == 4


def test_synchroniser_out_of_order_arrival_and_reset() -> None:
    s: StampSynchroniser[str] = StampSynchroniser(slop_ns=30 * MS, queue_size=10)
    s.add("source", 220 * MS, "s220")
    s.add("source", 200 * MS, "s200")  # arrives late: still sorted in
    assert s.add("target", 201 * MS, "t201").source == "s200"
    # One topic lagging the other by seconds is no restart...
    s.add("source", 10_000 * MS, "s10000")
    assert s.add("target", 3_000 * MS, "t3000") is None and s.resets == 0
    # ...but a topic's own stamps jumping back (a replay restarting) clears the queues.
    s.add("source", 0, "restart")
    assert s.resets == 1 and s.pending("source") == 1 and s.pending("target") == 0


def test_synchroniser_rejects_bad_role() -> None:
    with pytest.raises(ValueError):
        StampSynchroniser(10).add("left", 0, None)


def test_pose_buffer_interpolates_and_limits_gap() -> None:
    b = PoseBuffer(max_gap_ns=100 * MS)
    b.add(0, se2(0, 0, 0))
    b.add(100 * MS, se2(1, 0, np.radians(10)))
    T = b.pose_at(50 * MS)
    assert np.allclose(T[:3, 3], [0.5, 0, 0]) and np.isclose(np.degrees(yaw_of(T)), 5.0)
    assert np.allclose(b.pose_at(100 * MS), se2(1, 0, np.radians(10)))
    assert np.allclose(b.pose_at(150 * MS), se2(1, 0, np.radians(10)))  # nearest, within gap
    assert b.pose_at(300 * MS) is None
    assert not b.awaits(100 * MS) and b.awaits(101 * MS)  # a later guess may still come
    assert not b.awaits(201 * MS)  # beyond the gap: the stream stopped, nothing to wait for
    b.add(50 * MS, se2(5, 5, 0))  # backwards: the buffer restarts
    assert len(b) == 1
    assert not PoseBuffer(max_gap_ns=1).awaits(0)


def test_interpolate_pose_endpoints() -> None:
    A, B = se2(1, 2, 0.3), se2(-4, 1, -2.0)
    assert np.allclose(interpolate_pose(A, B, 0.0), A) and np.allclose(
        interpolate_pose(A, B, 1.0), B
    )


def _scan(stamp_s: float) -> Scan:
    return Scan(points=np.zeros((3, 3)), stamp_ns=int(stamp_s * 1e9), frame_id="radar")


def test_motion_exceeds() -> None:
    assert not motion_exceeds(se2(1.0, 0, np.radians(2)), 2.0, 5.0)
    assert motion_exceeds(se2(2.0, 0, 0), 2.0, 5.0)
    assert motion_exceeds(se2(0.1, 0, np.radians(6)), 2.0, 5.0)
    assert motion_exceeds(np.eye(4), 0.0, 5.0)  # 0 m: every scan


def test_keyframes_every_n_metres_and_chain() -> None:
    tr = KeyframeTracker(distance_m=2.0, angle_deg=10.0, reset_after_failures=3)
    tr.start(_scan(0), None, np.eye(4))
    step = se2(0.8, 0, 0)  # 0.8 m per scan, registered against the keyframe
    truth = np.eye(4)
    new_kf = []
    for k in range(1, 8):
        truth = truth @ step
        T_kf_from_scan = invert(tr.keyframe.T_odom_from_sensor) @ truth
        T_odom, cov, became = tr.accept(_scan(k), T_kf_from_scan, None, np.eye(6) * 0.01)
        assert np.allclose(T_odom, truth)
        new_kf.append(became)
    # keyframes after 2.4 m (scan 3) and again 2.4 m later (scan 6)
    assert new_kf == [False, False, True, False, False, True, False]
    assert tr.keyframes == 3
    assert cov[0, 0] > 0.01  # covariance grew along the chain


def test_keyframes_follow_coarse_motion_when_known() -> None:
    tr = KeyframeTracker(distance_m=2.0, angle_deg=10.0, reset_after_failures=3)
    tr.start(_scan(0), se2(100, 0, 0), np.eye(4))
    # The registration says 0.5 m, the coarse poses say 3 m: the coarse motion decides.
    assert np.allclose(tr.prior(se2(103, 0, 0)), se2(3, 0, 0))
    _, _, became = tr.accept(_scan(1), se2(0.5, 0, 0), se2(103, 0, 0))
    assert became


def test_keyframe_reset_after_failures_dead_reckons_on_coarse() -> None:
    tr = KeyframeTracker(distance_m=2.0, angle_deg=10.0, reset_after_failures=2)
    tr.start(_scan(0), se2(0, 0, 0), np.eye(4))
    assert not tr.reject(_scan(1), se2(1, 0, 0))
    assert tr.consecutive_failures == 1
    assert tr.reject(_scan(2), se2(2, 0, 0))
    assert tr.resets == 1 and tr.consecutive_failures == 0
    assert tr.keyframe.scan.stamp_ns == int(2e9)
    assert np.allclose(tr.keyframe.T_odom_from_sensor, se2(2, 0, 0))


def test_keyframe_guess_is_none_without_coarse_poses():
    tr = KeyframeTracker(2.0, 10.0, 3)
    tr.start(Scan(points=np.zeros((1, 3))), None)
    assert tr.guess(se2(3, 0, 0)) is None and np.allclose(tr.prior(se2(3, 0, 0)), np.eye(4))
