"""EMA teacher: the cosine momentum schedule and the parameter + BatchNorm-buffer update."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from direg_core.training.ema import ema_momentum, make_teacher, update_teacher


def test_schedule_follows_the_cosine_from_start_to_end() -> None:
    total = 100
    assert ema_momentum(0, total, 0.9, 1.0) == pytest.approx(0.9)
    assert ema_momentum(50, total, 0.9, 1.0) == pytest.approx(0.95)
    assert ema_momentum(100, total, 0.9, 1.0) == pytest.approx(1.0)
    assert ema_momentum(250, total, 0.9, 1.0) == pytest.approx(1.0)  # past the plan: frozen
    for s in (7, 33, 81):
        assert ema_momentum(s, total, 0.9, 1.0) == pytest.approx(
            1 - 0.1 * (math.cos(math.pi * s / total) + 1) / 2
        )
    vals = [ema_momentum(s, total) for s in range(total + 1)]
    assert all(b >= a for a, b in zip(vals, vals[1:]))


def _net() -> nn.Module:
    return nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4), nn.Linear(4, 2))


def test_update_averages_parameters_and_batchnorm_buffers() -> None:
    torch.manual_seed(0)
    student = _net()
    teacher = make_teacher(student)
    assert not any(p.requires_grad for p in teacher.parameters()) and not teacher.training
    # Move the student: new weights and new BatchNorm statistics.
    with torch.no_grad():
        for p in student.parameters():
            p.add_(torch.randn_like(p))
    student.train()
    student(torch.randn(16, 3) * 3 + 1)
    t_before = {k: v.clone() for k, v in teacher.state_dict().items()}
    s_now = student.state_dict()
    update_teacher(teacher, student, 0.9)
    for k, v in teacher.state_dict().items():
        if k.endswith("num_batches_tracked"):
            assert torch.equal(v, s_now[k])
        else:
            torch.testing.assert_close(v, 0.9 * t_before[k] + 0.1 * s_now[k])
    assert not torch.equal(teacher[1].running_mean, t_before["1.running_mean"])


def test_alpha_zero_copies_and_alpha_one_freezes() -> None:
    student = _net()
    teacher = make_teacher(_net())
    frozen = {k: v.clone() for k, v in teacher.state_dict().items()}
    update_teacher(teacher, student, 1.0)
    for k, v in teacher.state_dict().items():
        if not k.endswith("num_batches_tracked"):
            assert torch.equal(v, frozen[k])
    update_teacher(teacher, student, 0.0)
    for k, v in teacher.state_dict().items():
        assert torch.equal(v, student.state_dict()[k])
