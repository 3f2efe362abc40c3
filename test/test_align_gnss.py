"""direg align's GNSS error model: the chain whitens the simulator's receiver errors, its factors'
Jacobians are right, and a graph solved under it recovers a drive that independent fixes bend."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from direg_core.evaluation.trajectory import ate
from direg_core.mapping.config import AlignConfig
from direg_core.mapping.gnss import (
    GnssErrorModel,
    _first_error,
    _step_error,
    chain_innovations,
    fix_chain,
)
from direg_core.mapping.graph import EDGE_KINDS, PoseGraph, between
from direg_core.mapping.optimize import solve
from direg_core.sim.config import GnssConfig
from direg_core.sim.gnss import gnss_errors

gtsam = pytest.importorskip("gtsam", reason="GTSAM (pip gtsam) is not installed")
PERIOD_NS = 300_000_000


def _road(n: int, offset: float = 0.0) -> np.ndarray:
    """n poses 3 m apart on a gently curving road, ``offset`` m to its left."""
    s = np.arange(n) * 3.0
    yaw = np.arctan(0.004 * s)
    return np.c_[s - offset * np.sin(yaw), 0.002 * s**2 + offset * np.cos(yaw), yaw]


def _graph(
    truth: np.ndarray, drive: np.ndarray, fixes: np.ndarray, odo_sigma: float, seed: int = 0
) -> PoseGraph:
    """Odometry edges between each drive's consecutive scans and a cross-drive edge every 10
    scans, each with noise of ``odo_sigma`` m (and odo_sigma / 100 rad), its stated sigma."""
    idx = np.concatenate([np.arange((drive == d).sum()) for d in np.unique(drive)])
    step = np.flatnonzero(drive[1:] == drive[:-1])
    edges = [np.c_[step, step + 1]]
    n0 = int((drive == 0).sum())
    if drive.max() > 0:
        k = np.arange(0, n0, 10)
        edges.append(np.c_[k, n0 + k])
    e = np.vstack(edges)
    kind = np.r_[np.full(len(step), EDGE_KINDS.index("odometry")), np.full(len(e) - len(step), 1)]
    sigma = np.array([odo_sigma, odo_sigma, odo_sigma / 100])
    return PoseGraph(
        drive_names=[f"d{d}" for d in np.unique(drive)],
        drive=drive,
        index=idx,
        stamp=idx * PERIOD_NS,
        initial=fixes.copy(),
        prior=fixes,
        prior_information=np.diag(1 / np.array([40.0, 40.0, 0.6]) ** 2),
        edges=e,
        kind=kind,
        z=between(truth[e[:, 0]], truth[e[:, 1]])
        + np.random.default_rng(seed).normal(0.0, 1.0, (len(e), 3)) * sigma,
        information=np.repeat(np.diag(1 / sigma**2)[None], len(e), 0),
    )


def test_the_chain_whitens_the_simulated_receivers_errors() -> None:
    """Under the simulator's own GNSS model, the chain's innovations are unit white noise."""
    cfg = GnssConfig()
    rng = np.random.default_rng(0)
    n, drives = 2000, 3
    t = np.arange(n) * PERIOD_NS / 1e9
    err = np.vstack([gnss_errors(t, cfg, rng) for _ in range(drives)])
    truth = np.vstack([_road(n)] * drives)
    drive = np.repeat(np.arange(drives), n)
    graph = _graph(truth, drive, truth + err, odo_sigma=0.1)
    model = GnssErrorModel.of(AlignConfig())
    chain = fix_chain(graph, model)
    assert (chain.prev < 0).sum() == drives  # one chain start per drive
    inn = chain_innovations(graph, truth, np.zeros((drives, 3)), chain)[chain.prev >= 0]
    assert np.allclose(inn.std(0), 1.0, atol=0.05)
    assert abs(np.corrcoef(inn[:-1, 0], inn[1:, 0])[0, 1]) < 0.05  # white, not a walk
    raw = (graph.prior - truth)[chain.prev >= 0] / model.total
    assert abs(np.corrcoef(raw[:-1, 0], raw[1:, 0])[0, 1]) > 0.9  # the fixes' errors are


def test_the_gnss_factors_jacobians_match_numeric_differences() -> None:
    rng = np.random.default_rng(3)
    fix, before = rng.normal(size=3), rng.normal(size=3)
    a = np.array([0.98, 0.98, 0.97])
    values = gtsam.Values()
    values.insert(0, gtsam.Pose2(1.0, 2.0, 0.7))
    values.insert(1, gtsam.Pose2(0.5, 1.0, -2.4))
    values.insert(2, np.array([0.3, -0.2, 0.05]))
    unit = gtsam.noiseModel.Unit.Create(3)
    for keys, fn in (([0, 1, 2], _step_error(fix, before, a)), ([0, 2], _first_error(fix))):
        factor = gtsam.CustomFactor(unit, keys, fn)
        J, _ = factor.linearize(values).jacobian()
        e0 = factor.unwhitenedError(values)
        numeric = np.zeros_like(J)
        for c, key in enumerate(keys):
            for i in range(3):
                d = np.zeros(3)
                d[i] = 1e-7
                moved = gtsam.Values(values)
                if key < 2:
                    moved.update(key, values.atPose2(key).retract(d))
                else:
                    moved.update(key, values.atVector(key) + d)
                numeric[:, 3 * c + i] = (factor.unwhitenedError(moved) - e0) / 1e-7
        assert np.allclose(J, numeric, atol=1e-5)


def test_the_receivers_model_keeps_a_drifting_drive_straighter_than_independent_fixes() -> None:
    """Loose odometry (1 m per step) over two drives whose fixes carry the simulated receiver's
    errors: the chain knows the fixes' error changes little from one to the next, so it keeps
    each drive's shape where independent (inflated) fixes let it wander."""
    cfg = GnssConfig()
    rng = np.random.default_rng(1)
    n = 400
    t = np.arange(n) * PERIOD_NS / 1e9
    truth = np.vstack([_road(n), _road(n, offset=3.5)])
    err = np.vstack([gnss_errors(t, cfg, rng) for _ in range(2)])
    drive = np.repeat([0, 1], n)
    graph = _graph(truth, drive, truth + err, odo_sigma=1.0)
    chained = solve(graph, AlignConfig(robust_kernel="none", gnss_model="gauss_markov"))
    independent = solve(graph, AlignConfig(robust_kernel="none", gnss_model="independent"))
    gm, ind = ate(chained.poses, truth)["rmse"], ate(independent.poses, truth)["rmse"]
    assert gm < 0.7 * ind, (gm, ind)
    assert chained.gnss_bias.shape == (2, 3) and np.all(independent.gnss_bias == 0)


def test_both_models_place_a_rigid_drive_by_its_fixes() -> None:
    truth = _road(50)
    graph = _graph(truth, np.zeros(50, np.int64), truth + [0.5, -0.3, 0.01], odo_sigma=0.01)
    for model in ("independent", "gauss_markov"):
        sol = solve(graph, dataclasses.replace(AlignConfig(), gnss_model=model))
        assert ate(sol.poses, truth)["max"] < 0.15  # 50 steps of 1 cm noise
        assert np.any(sol.gnss_bias != 0) == (model == "gauss_markov")
