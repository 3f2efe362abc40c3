"""Registrar: one pair in, pose out; the RANSAC prior gate bounds a known prior only."""
from __future__ import annotations

import numpy as np
import torch

from direg_core.cloud import Scan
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
