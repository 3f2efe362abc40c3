"""The student's half of a training step: forward, hardest-contrastive loss, SGD, EMA."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import nn

from direg_core.config import DiregConfig
from direg_core.training.data import StudentPair
from direg_core.training.ema import update_teacher
from direg_core.training.hardest_contrastive import NegativeExclusion, hardest_contrastive_loss
from direg_core.training.logging import StepStats


def student_step(
    student: nn.Module,
    teacher: nn.Module | None,
    optimizer: torch.optim.Optimizer,
    students: Sequence[StudentPair],
    positives: Sequence[np.ndarray],
    rng: np.random.Generator,
    cfg: DiregConfig,
    device: str,
    alpha: float,
    stats: StepStats,
    negatives: Sequence[np.ndarray] | None = None,
    ema_student: nn.Module | None = None,
    after_step: Callable[[nn.Module], None] | None = None,
) -> None:
    """Student forward on the labelled pairs, hardest-contrastive loss, SGD step, EMA update.

    Sources and targets are normalised apart, as in FCGF's trainer, which runs two forwards
    (BatchNorm statistics per side); here one forward does it with ``norm_groups``, which costs
    fewer per-layer calls. Their rows are concatenated and positives offset, so negatives come
    from the whole batch. A batch without a single positive skips the update (and the EMA step).

    ``student`` is what runs the forward (a DDP wrapper under torchrun); ``ema_student`` the bare
    module the teacher follows (default ``student``); ``after_step(ema_student)`` runs between the
    SGD step and the EMA (the ranks' BatchNorm statistics are averaged there).
    """
    from direg_core.model.features import extract_features  # late: the model package is heavy

    tc = cfg.train
    keep = [k for k, p in enumerate(positives) if len(p)]
    stats.values["labelled_pairs"] = float(len(keep))
    if not keep:
        return
    sp = [students[k] for k in keep]
    with stats.timer("data"):
        n0, n1 = [len(s.source) for s in sp], [len(s.target) for s in sp]
        o0, o1 = np.cumsum([0] + n0[:-1]), np.cumsum([0] + n1[:-1])
        pos = np.concatenate([positives[k] + [a, b] for k, a, b in zip(keep, o0, o1)])
        # Rival negatives (train.rival_negatives) offset like the positives; None: the paper's loss.
        neg = (
            np.concatenate([negatives[k] + [a, b] for k, a, b in zip(keep, o0, o1)])
            if negatives is not None and cfg.train.rival_negatives
            else None
        )
        excl = NegativeExclusion(
            points0=np.concatenate([s.source.points for s in sp]),
            points1=np.concatenate([s.target.points for s in sp]),
            cloud0=np.repeat(np.arange(len(sp)), n0),
            cloud1=np.repeat(np.arange(len(sp)), n1),
            radius=tc.neg_exclusion_voxels * cfg.voxel.voxel_size,
        )
    with stats.timer("student_fwd_loss"):
        student.train()
        clouds = [s.source for s in sp] + [s.target for s in sp]
        feats = extract_features(student, clouds, device, grad=True, norm_groups=(len(sp),) * 2)
        f0, f1 = torch.cat(feats[: len(sp)]), torch.cat(feats[len(sp) :])
        out = hardest_contrastive_loss(
            f0,
            f1,
            pos,
            rng,
            tc.num_pos_per_batch,
            tc.num_neg_per_batch,
            tc.pos_margin,
            tc.neg_margin,
            excl,
            neg,
            tc.rival_weight,
        )
    with stats.timer("backward_ema"):
        optimizer.zero_grad(set_to_none=True)
        out.loss.backward()
        optimizer.step()
        bare = student if ema_student is None else ema_student
        if after_step is not None:
            with stats.timer("sync"):
                after_step(bare)
        if teacher is not None:
            update_teacher(teacher, bare, alpha)
    stats.values.update(
        loss=out.loss.item(),
        pos_loss=out.pos_loss.item(),
        neg_loss=out.neg_loss.item(),
        sampled_positives=float(out.num_pos),
    )
    if out.rival_loss is not None:
        stats.values.update(rival_loss=out.rival_loss.item(), rival_negatives=float(out.num_rival))
