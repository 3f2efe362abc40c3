"""The fleet map's pose graph: its conventions, a known solution recovered, the robust kernel,
g2o text through GTSAM's reader, covariances moved between frames, trajectory errors and TUM
files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from direg_core.evaluation.trajectory import ate, read_tum, write_tum
from direg_core.mapping.config import AlignConfig
from direg_core.mapping.graph import (
    EDGE_KINDS,
    PoseGraph,
    between,
    compose,
    read_g2o,
    right_covariance,
    write_g2o,
)
from direg_core.mapping.optimize import solve

gtsam = pytest.importorskip("gtsam", reason="GTSAM (pip gtsam) is not installed")
ODO, CROSS = EDGE_KINDS.index("odometry"), EDGE_KINDS.index("cross_drive")


def _truth(n: int = 12) -> np.ndarray:
    """Two drives of n scans along one curved road, 3 m apart, the second 1 m to the left."""
    s = np.arange(n) * 3.0
    a = np.c_[s, 0.002 * s**2, np.arctan(0.004 * s)]
    b = a + [0.5, 1.0, 0.0]
    return np.vstack([a, b])


def _graph(truth: np.ndarray, gnss_error: np.ndarray, wrong: bool = False) -> PoseGraph:
    n = len(truth) // 2
    pairs = [(k, k + 1) for k in range(n - 1)] + [(n + k, n + k + 1) for k in range(n - 1)]
    kinds = [ODO] * len(pairs)
    pairs += [(k, n + k) for k in range(0, n, 2)]  # cross-drive every other scan
    kinds += [CROSS] * (len(pairs) - len(kinds))
    e = np.array(pairs)
    z = between(truth[e[:, 0]], truth[e[:, 1]])
    if wrong:  # one cross-drive edge slid 10 m along the road
        e = np.vstack([e, [4, n + 4]])
        z = np.vstack([z, between(truth[4], truth[n + 4]) + [10.0, 0.0, 0.0]])
        kinds.append(CROSS)
    gnss = truth + gnss_error
    sigma = np.array([0.05, 0.05, np.radians(0.2)])
    return PoseGraph(
        drive_names=["a", "b"],
        drive=np.repeat([0, 1], n),
        index=np.tile(np.arange(n), 2),
        stamp=np.tile(np.arange(n) * 300_000_000, 2),
        initial=gnss.copy(),
        prior=gnss,
        prior_information=np.diag([1 / 3.0**2, 1 / 3.0**2, 1 / np.radians(4.0) ** 2]),
        edges=e,
        kind=np.array(kinds),
        z=z,
        information=np.repeat(np.diag(1 / sigma**2)[None], len(e), 0),
    )


def _gnss_error(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.normal(0, 3.0, (n, 2)), rng.normal(0, np.radians(3.0), n)]


def test_a_tiny_graph_with_a_known_solution_is_recovered() -> None:
    truth = _truth()
    graph = _graph(truth, _gnss_error(len(truth)))
    sol = solve(graph, AlignConfig())
    # Exact relative edges: the map is rigid, only placed by the noisy fixes.
    assert ate(sol.poses, truth)["max"] < 0.02
    assert ate(graph.prior, truth)["rmse"] > 1.0
    assert np.all(sol.edge_weight > 0.99)


def test_a_wrong_edge_is_down_weighted_by_the_robust_kernel() -> None:
    truth = _truth()
    graph = _graph(truth, _gnss_error(len(truth)), wrong=True)
    robust = solve(graph, AlignConfig(robust_kernel="cauchy"))
    plain = solve(graph, AlignConfig(robust_kernel="none"))
    assert robust.edge_weight[-1] < 0.01 and np.all(robust.edge_weight[:-1] > 0.9)
    assert ate(robust.poses, truth)["max"] < 0.05
    assert ate(plain.poses, truth)["max"] > 1.0  # the slide bends the map without the kernel


def test_g2o_round_trips_through_gtsams_reader(tmp_path: Path) -> None:
    truth = _truth()
    graph = _graph(truth, _gnss_error(len(truth)))
    path = write_g2o(graph, tmp_path / "graph.g2o")
    ours = read_g2o(path)
    assert ours.fixed == {0} and len(ours.vertices) == len(truth) + 1
    assert np.allclose(ours.information[len(truth) :], graph.information)
    factors, initial = gtsam.readG2o(str(path), False)
    assert initial.size() == len(truth) + 1
    assert factors.size() == len(truth) + len(graph.edges)  # fixes (edges from 0) + edges
    # GTSAM's own solution of the file, with vertex 0 held at the origin, is direg's.
    factors.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    result = gtsam.LevenbergMarquardtOptimizer(factors, initial).optimize()
    theirs = np.array([[result.atPose2(k + 1).x(), result.atPose2(k + 1).y()] for k in range(24)])
    ours_sol = solve(graph, AlignConfig(robust_kernel="none")).poses
    assert np.abs(theirs - ours_sol[:, :2]).max() < 1e-4


def test_right_covariance_is_the_left_one_moved_into_the_source_frame() -> None:
    z = np.array([12.0, -3.0, 0.4])
    xi_left = np.array([1e-4, -2e-4, 3e-5])  # a small motion in the target frame
    moved = compose(xi_left, z)
    xi_right = between(z, moved)  # the same motion, seen from the source frame
    cov6 = np.zeros((6, 6))
    cov6[np.ix_([0, 1, 5], [0, 1, 5])] = np.outer(xi_left, xi_left)
    # equal to first order in the motion (the pose composition is not the exponential map)
    assert np.allclose(right_covariance(cov6, z), np.outer(xi_right, xi_right), rtol=1e-3, atol=0)


def test_ate_aligns_a_rigidly_moved_trajectory_and_tum_round_trips(tmp_path: Path) -> None:
    truth = _truth()
    c, s = np.cos(0.3), np.sin(0.3)
    moved = np.c_[truth[:, :2] @ np.array([[c, -s], [s, c]]).T + [5.0, -2.0], truth[:, 2] + 0.3]
    assert ate(moved, truth)["max"] < 1e-9
    assert ate(moved, truth, align=False)["rmse"] > 5.0
    stamps = np.arange(len(truth)) * 300_000_000 + 1_700_000_000 * 10**9
    t, poses = read_tum(write_tum(tmp_path / "a.tum", stamps, moved))
    assert np.allclose(t, stamps / 1e9) and np.allclose(poses, moved, atol=1e-6)
