"""The batched torch SE(2) RANSAC chooses what the numpy solver chooses, pair by pair, on fixed
seeds: the pose, the inliers, the draws, the ambiguity and the rival poses; and the registrar gives
the same registrations on either backend."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from direg_core.config import RansacConfig
from direg_core.solvers import solve_many, uses_torch_ransac
from direg_core.solvers.ransac2d import ransac_2d
from direg_core.solvers.ransac2d_batch import ransac_2d_batch
from direg_core.solvers.result import SolverResult
from direg_core.transforms import apply, se2

DEVICES = [
    "cpu",
    pytest.param(
        "cuda",
        marks=pytest.mark.skipif(
            not torch.cuda.is_available(), reason="no CUDA device (torch.cuda.is_available())"
        ),
    ),
]


def _problem(
    rng: np.random.Generator, K: int, inliers: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K correspondences, a fraction ``inliers`` of them true under a random SE(2) pose, the rest
    uniform; the anchor a few metres off."""
    P = rng.uniform(-40, 40, (K, 2))
    T = se2(rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-0.3, 0.3))
    Q = apply(T, np.c_[P, np.zeros(K)])[:, :2] + rng.normal(0, 0.1, (K, 2))
    out = rng.random(K) > inliers
    Q[out] = rng.uniform(-40, 40, (int(out.sum()), 2))
    return P, Q, rng.uniform(-3, 3, 2)


def _same(a: SolverResult, b: SolverResult) -> None:
    np.testing.assert_allclose(b.T, a.T, atol=1e-9)
    np.testing.assert_array_equal(b.inliers, a.inliers)
    assert (b.iterations, b.ok, b.reason, b.num_inliers) == (
        a.iterations,
        a.ok,
        a.reason,
        a.num_inliers,
    )
    np.testing.assert_allclose(b.ambiguity, a.ambiguity, atol=1e-9)
    assert len(b.T_rivals) == len(a.T_rivals)
    for x, y in zip(a.T_rivals, b.T_rivals):
        np.testing.assert_allclose(y, x, atol=1e-9)


# Sizes cover one pair per code path: few, nearest-neighbour (K <= 512, scored on all), top-k
# candidates (K > 512, preemptive), and the failures (too few, coincident points).
SIZES = [(40, 0.5), (150, 0.3), (400, 0.15), (1700, 0.08), (2000, 0.05)]
CONFIGS = {
    "default": RansacConfig(),
    "no prior": RansacConfig(prior_sigma_m=0.0),
    "gated, 3 rivals": RansacConfig(max_correction_m=4.0, max_correction_deg=10.0, num_rivals=3),
    "tight prior, 2 rivals": RansacConfig(prior_sigma_m=1.0, num_rivals=2),
    "no refine": RansacConfig(refine=False),
}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", list(CONFIGS))
def test_batched_ransac_chooses_what_the_numpy_solver_chooses(name: str, device: str) -> None:
    rng = np.random.default_rng(list(CONFIGS).index(name))
    cfg = CONFIGS[name]
    problems = [_problem(rng, K, w) for K, w in SIZES]
    problems.append((np.zeros((1, 2)), np.zeros((1, 2)), None))  # too few
    problems.append((np.zeros((5, 2)), np.ones((5, 2)), None))  # coincident points
    expected = [ransac_2d(P, Q, 1.0, cfg, a) for P, Q, a in problems]
    got = ransac_2d_batch(problems, 1.0, cfg, device)
    assert len(got) == len(expected)
    for a, b in zip(expected, got):
        _same(a, b)
    assert any(len(r.T_rivals) for r in got)  # the rival search was exercised
    assert not got[-1].ok and not got[-2].ok


@pytest.mark.parametrize("device", DEVICES)
def test_each_pair_stops_after_the_batch_where_the_numpy_solver_stops(device: str) -> None:
    """20k draws in batches of 5,000 with the confidence bound: a pair with many inliers stops
    after the first batch, one with 2 % inliers only after a later one, in both solvers."""
    rng = np.random.default_rng(5)
    cfg = RansacConfig(iterations=20_000, confidence=0.999, prior_sigma_m=0.0)
    problems = [_problem(rng, 300, 0.6), _problem(rng, 300, 0.02)]
    expected = [ransac_2d(P, Q, 1.0, cfg, a) for P, Q, a in problems]
    got = ransac_2d_batch(problems, 1.0, cfg, device)
    assert expected[0].iterations == 5000 and 5000 < expected[1].iterations < 20_000
    for a, b in zip(expected, got):
        _same(a, b)


def test_no_valid_sample_fails_with_the_numpy_solvers_reason() -> None:
    rng = np.random.default_rng(2)
    P, Q, a = _problem(rng, 50, 0.5)
    cfg = RansacConfig(min_sample_distance=1e4)
    (got,) = ransac_2d_batch([(P, Q, a)], 1.0, cfg)
    _same(ransac_2d(P, Q, 1.0, cfg, a), got)
    assert "no valid 2-point sample" in got.reason


def test_solve_many_picks_the_backend_by_option_dimension_and_device() -> None:
    auto, numpy_, torch_ = (RansacConfig(backend=b) for b in ("auto", "numpy", "torch"))
    assert not uses_torch_ransac(auto, 2, "cpu")  # numpy is faster on a CPU
    assert uses_torch_ransac(auto, 2, "cuda:0")
    assert uses_torch_ransac(torch_, 2, "cpu")
    assert not uses_torch_ransac(numpy_, 2, "cuda")
    assert not uses_torch_ransac(torch_, 3, "cuda")  # 3-D keeps open3d
    rng = np.random.default_rng(4)
    problems = [_problem(rng, 200, 0.3) for _ in range(3)]
    for a, b in zip(
        solve_many(problems, 2, 1.0, numpy_), solve_many(problems, 2, 1.0, torch_, "cpu")
    ):
        _same(a, b)


def test_registrar_gives_the_same_registrations_on_either_backend(monkeypatch) -> None:
    from test_registrar import _pair_10m_apart, _registrar

    import direg_core.solvers.ransac2d_batch as batch_module
    from direg_core.cloud import ScanPair
    from direg_core.registrar import Registrar

    batches: list[int] = []  # the torch backend really solves the batch's pairs together
    real = batch_module.ransac_2d_batch

    def spy(problems, *args, **kw):
        batches.append(len(problems))
        return real(problems, *args, **kw)

    monkeypatch.setattr(batch_module, "ransac_2d_batch", spy)

    source, target = _pair_10m_apart()
    pairs = [ScanPair(source, target, se2(9.0 + 0.3 * k, 0.5, 0.02 * k)) for k in range(3)]
    regs = {}
    for backend in ("numpy", "torch"):
        base = _registrar(gate_m=0.0, prior_sigma_m=4.0)
        cfg = replace(base.cfg, ransac=replace(base.cfg.ransac, backend=backend))
        regs[backend] = Registrar(cfg, base.model).register_many(pairs, check_cycle=True)
    assert batches == [3, 3]  # forward, then the cycle check's reverse solves
    for a, b in zip(regs["numpy"], regs["torch"]):
        np.testing.assert_allclose(b.T_target_from_source, a.T_target_from_source, atol=1e-9)
        np.testing.assert_array_equal(b.inliers, a.inliers)
        np.testing.assert_allclose(b.cycle_error_m, a.cycle_error_m, atol=1e-9)
        assert b.ok == a.ok and b.ambiguity == pytest.approx(a.ambiguity, abs=1e-9)
