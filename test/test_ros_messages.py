"""Message builders: pose round trips, twist, covariance from inliers, markers, diagnostics."""

from __future__ import annotations

import numpy as np

from direg_core.transforms import apply, se2
from direg_ros import messages as m


def test_pose_round_trip_and_mount() -> None:
    T = se2(3.0, -2.0, 0.7)
    T[2, 3] = 0.4
    assert np.allclose(m.matrix_from_pose(m.pose_from_matrix(T)), T)
    tf = m.transform_msg(T, 5, "odom", "base_link")
    assert (
        np.allclose(m.matrix_from_transform(tf.transform), T) and tf.child_frame_id == "base_link"
    )
    assert np.allclose(m.matrix_from_xyz_rpy([3.0, -2.0, 0.4, 0.0, 0.0, 0.7]), T)


def test_twist_in_child_frame() -> None:
    # 1 m forward and 0.1 rad left in 0.1 s, heading 90 deg in odom: 10 m/s forward, 1 rad/s yaw
    a, b = se2(5, 5, np.pi / 2), se2(5, 5, np.pi / 2) @ se2(1.0, 0, 0.1)
    tw = m.twist_between(a, b, 0.1)
    assert np.isclose(tw[5], 1.0) and abs(np.hypot(tw[0], tw[1]) - 10.0) < 1e-9
    assert tw[0] > 9.9


def test_covariance_from_inliers_scales_with_noise_and_geometry() -> None:
    rng = np.random.default_rng(0)
    ref = rng.uniform(-40, 40, (300, 2))
    small = m.covariance_from_inliers(ref + rng.normal(0, 0.05, ref.shape), ref, 2, 0.1)
    large = m.covariance_from_inliers(ref + rng.normal(0, 0.5, ref.shape), ref, 2, 0.1)
    assert np.all(np.linalg.eigvalsh(small) > 0)
    assert large[0, 0] > 10 * small[0, 0] and large[5, 5] > 10 * small[5, 5]
    # the voxel quantisation floor: exact matches are not infinitely certain
    exact = m.covariance_from_inliers(ref, ref, 2, 0.5)
    assert exact[0, 0] >= 0.5**2 / 12 / 300 * 0.9
    # one correspondence cannot fix a rotation: reported as unknown
    assert m.covariance_from_inliers(ref[:1], ref[:1], 2, 0.1)[0, 0] >= 1e5


def test_covariance_3d_is_symmetric_positive() -> None:
    rng = np.random.default_rng(1)
    ref = rng.uniform(-5, 5, (200, 3))
    moved = apply(np.eye(4), ref) + rng.normal(0, 0.02, ref.shape)
    cov = m.covariance_from_inliers(moved, ref, 3, 0.05)
    assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_markers_and_diagnostics() -> None:
    a = np.zeros((4, 3))
    b = np.ones((4, 3))
    arr = m.correspondence_markers(a, b, np.array([True, True, False, True]), 7, "radar")
    assert [len(x.points) for x in arr.markers] == [6, 2]
    assert arr.markers[0].color.g > arr.markers[0].color.r  # inliers green
    d = m.diagnostic_array("n: registration", "radar", "WARN", "why", {"x": 0.5, "k": 3}, 10)
    assert d.status[0].level == b"\x01" and m.diagnostic_values(d) == {"x": "0.5", "k": "3"}


def test_score_consecutive_counts_missing_and_wrong_poses() -> None:
    """The end-to-end scorer: exact poses succeed, a 1 m error fails, a missing pose fails."""
    from direg_core.cloud import Scan
    from direg_core.config import EvalConfig
    from direg_core.transforms import invert, se2
    from direg_ros.evaluation import score_consecutive

    poses = [se2(2.0 * k, 0.1 * k, 0.01 * k) for k in range(5)]
    scans = [
        Scan(points=np.zeros((1, 3)), stamp_ns=k, T_map_from_sensor_gt=T)
        for k, T in enumerate(poses)
    ]
    rel = {k: invert(poses[k - 1]) @ poses[k] for k in range(1, 5)}
    rel[2] = rel[2] @ se2(1.0, 0.0, 0.0)  # 1 m off: a failure
    del rel[4]  # never published: a failure too
    s = score_consecutive(scans, rel, EvalConfig())
    assert s["n"] == 4 and s["RR"] == 0.5 and s["RTE"] < 1e-9
