"""Registrar: one pair in, pose out; the RANSAC prior gate bounds a known prior only; the
forward-backward check."""
from __future__ import annotations

import numpy as np
import torch

from direg_core.cloud import Scan, ScanPair
from direg_core.config import DiregConfig
from direg_core.model import build_model
from direg_core.registrar import Registrar


def _pair_10m_apart() -> tuple[Scan, Scan]:
    rng = np.random.default_rng(0)
    xy = rng.uniform(-30, 30, (300, 2))
    rcs = rng.uniform(-10, 20, (300, 1)).astype(np.float32)
    target = Scan(points=np.column_stack([xy, np.zeros(300)]), features=rcs, feature_names=("rcs",))
    # the source sensor sits 10 m ahead: T_target_from_source is a 10 m shift along x
    source = Scan(points=target.points - [10.0, 0.0, 0.0], features=rcs, feature_names=("rcs",))
    return source, target


def _registrar(gate_m: float) -> Registrar:
    cfg = DiregConfig()
    cfg.model.encoder_channels, cfg.model.decoder_channels = [4, 8, 8, 8], [8, 8, 8, 8]
    cfg.model.out_channels = 8
    cfg.ransac.iterations, cfg.ransac.max_correction_m = 2000, gate_m
    torch.manual_seed(0)
    return Registrar(cfg, build_model(cfg).eval())


def test_without_a_prior_the_gate_is_off_and_the_search_global():
    source, target = _pair_10m_apart()
    reg = _registrar(gate_m=1.0).register(source, target)  # no prior known
    assert reg.ok
    assert np.allclose(reg.T_target_from_source[:2, 3], [10.0, 0.0], atol=0.05)


def test_a_given_prior_is_bounded_by_the_gate():
    source, target = _pair_10m_apart()
    free = _registrar(gate_m=0.0).register(source, target, np.eye(4))
    assert np.allclose(free.T_target_from_source[:2, 3], [10.0, 0.0], atol=0.05)
    gated = _registrar(gate_m=1.0).register(source, target, np.eye(4))
    assert np.linalg.norm(gated.T_target_from_source[:2, 3]) < 2.0  # stays near the prior


def test_a_refused_registration_names_only_the_gate_it_failed():
    source, target = _pair_10m_apart()
    registrar = _registrar(gate_m=0.0)
    registrar.cfg.registrar.min_inliers = 10**6  # unreachable; the ratio gate stays at 0
    reg = registrar.register(source, target, np.eye(4))
    assert not reg.ok
    assert "registrar.min_inliers" in reg.reason and "min_inlier_ratio" not in reg.reason


def test_the_cycle_check_agrees_on_a_clean_pair_and_is_off_by_default():
    source, target = _pair_10m_apart()
    registrar = _registrar(gate_m=0.0)
    plain = registrar.register_many([ScanPair(source, target, np.eye(4))])[0]
    assert np.isnan(plain.cycle_error_m) and np.isnan(plain.cycle_error_deg)
    checked = registrar.register_many([ScanPair(source, target, np.eye(4))], check_cycle=True)[0]
    assert checked.cycle_error_m < 0.05 and checked.cycle_error_deg < 0.1
    np.testing.assert_allclose(checked.T_target_from_source, plain.T_target_from_source, atol=1e-9)
    assert set(checked.timings) == {"network", "matching", "solver"}


def test_the_cycle_check_flags_poses_the_two_directions_disagree_on():
    source, target = _pair_10m_apart()
    rng = np.random.default_rng(1)
    # Unrelated clouds: any pose RANSAC finds is chance, and chance rarely repeats both ways.
    noise = Scan(points=np.column_stack([rng.uniform(-30, 30, (300, 2)), np.zeros(300)]),
                 features=source.features, feature_names=("rcs",))
    checked = _registrar(gate_m=0.0).register_many([ScanPair(noise, target, np.eye(4))],
                                                   check_cycle=True)[0]
    assert checked.cycle_error_m > 1.0 or checked.cycle_error_deg > 2.0
