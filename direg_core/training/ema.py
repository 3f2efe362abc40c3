"""The teacher: an exponential moving average of the student (DiReg), or the student itself.

The momentum follows DINO's cosine schedule, which DiReg's code uses per optimiser step:
``alpha(step) = end - (end - start) * (cos(pi * step / total) + 1) / 2``, from ``ema_start`` (0.9)
at step 0 to ``ema_end`` (1.0) at the planned last step, so the teacher follows the student
quickly at first and freezes towards the end.

The update covers BatchNorm's running statistics too (DiReg averages the whole ``state_dict``):
a teacher with the student's weights but stale statistics would normalise wrongly.
"""

from __future__ import annotations

import copy
import math

import torch
from torch import nn


def ema_momentum(step: int, total_steps: int, start: float = 0.9, end: float = 1.0) -> float:
    """Cosine momentum at ``step`` of ``total_steps`` (clamped to the end past the plan)."""
    if total_steps <= 0:
        return end
    s = min(max(step, 0), total_steps)
    return end - (end - start) * (math.cos(math.pi * s / total_steps) + 1.0) / 2.0


def make_teacher(student: nn.Module) -> nn.Module:
    """A frozen copy of the student (DiReg starts the teacher as the student), in eval mode."""
    teacher = copy.deepcopy(student)
    for p in teacher.parameters():
        p.requires_grad_(False)
    return teacher.eval()


@torch.no_grad()
def update_teacher(teacher: nn.Module, student: nn.Module, alpha: float) -> None:
    """``theta_t <- alpha theta_t + (1 - alpha) theta_s`` for parameters and float buffers.

    Integer buffers (BatchNorm's ``num_batches_tracked``) cannot be averaged; they are copied.
    """
    # Two whole-list (foreach) calls instead of two calls per tensor: 5.7 -> 4.3 ms per update
    # of the default network on one CPU thread.
    t_params = dict(teacher.named_parameters())
    targets: list[torch.Tensor] = []
    sources: list[torch.Tensor] = []
    for name, p_s in student.named_parameters():
        targets.append(t_params[name])
        sources.append(p_s.detach())
    t_bufs = dict(teacher.named_buffers())
    for name, b_s in student.named_buffers():
        b_t = t_bufs[name]
        if b_t.is_floating_point():
            targets.append(b_t)
            sources.append(b_s)
        else:
            b_t.copy_(b_s)
    if targets:
        torch._foreach_mul_(targets, alpha)
        torch._foreach_add_(targets, sources, alpha=1.0 - alpha)
