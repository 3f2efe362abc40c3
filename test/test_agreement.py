"""Forward-backward agreement: the unsupervised score that ranks runs (no ground truth)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_registrar import _pair_10m_apart, _registrar

from direg_core.cloud import Scan, ScanPair
from direg_core.errors import DiregInputError
from direg_core.evaluation.agreement import agrees, forward_backward_agreement
from direg_core.registrar import failed_registration


def _checked(ok: bool, m: float, deg: float):
    return replace(failed_registration(np.eye(4), ""), ok=ok, cycle_error_m=m, cycle_error_deg=deg)


def test_a_pair_agrees_only_when_checked_successful_and_within_both_bounds():
    assert agrees(_checked(True, 0.1, 0.2), 0.5, 1.0)
    assert not agrees(_checked(True, 0.6, 0.2), 0.5, 1.0)  # translation off
    assert not agrees(_checked(True, 0.1, 1.5), 0.5, 1.0)  # rotation off
    assert not agrees(_checked(True, 0.5, 0.2), 0.5, 1.0)  # strict, as the RR thresholds
    assert not agrees(_checked(True, float("nan"), float("nan")), 0.5, 1.0)  # never checked
    assert not agrees(_checked(False, 0.0, 0.0), 0.5, 1.0)  # refused pose


def test_bad_bounds_and_no_pairs_are_named():
    with pytest.raises(DiregInputError, match="max_m"):
        agrees(_checked(True, 0.1, 0.1), 0.0, 1.0)
    with pytest.raises(DiregInputError, match="at least one pair"):
        forward_backward_agreement(_registrar(gate_m=0.0), [], 0.5, 1.0)


def test_a_clean_pair_agrees_and_an_unrelated_one_does_not():
    source, target = _pair_10m_apart()
    rng = np.random.default_rng(1)
    noise = Scan(
        points=np.column_stack([rng.uniform(-30, 30, (300, 2)), np.zeros(300)]),
        features=source.features,
        feature_names=("rcs",),
    )
    registrar = _registrar(gate_m=0.0)
    clean, unrelated = ScanPair(source, target, np.eye(4)), ScanPair(noise, target, np.eye(4))
    # no ground truth is read: the pairs carry none
    assert clean.T_gt is None and unrelated.T_gt is None
    assert forward_backward_agreement(registrar, [clean], 0.5, 1.0) == 1.0
    assert forward_backward_agreement(registrar, [unrelated], 0.5, 1.0) == 0.0
    assert forward_backward_agreement(
        registrar, [clean, unrelated, clean], 0.5, 1.0
    ) == pytest.approx(2 / 3)
