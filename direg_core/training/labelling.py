"""The teacher's half of a training step: draw the pairs, augment them, label them, find positives.

A pure function of (step, the registrar's weights): everything random comes from
``step_rng`` / ``pair_rng`` and the pair order from ``batch_indices``, so the same step labelled in
another thread or process by a registrar holding the same weights gives the same batch. That is
what lets ``overlap.py`` label the next step beside the student's half of this one.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from torch import nn

from direg_core.cloud import ScanPair
from direg_core.config import DiregConfig
from direg_core.evaluation.metrics import overlap_fraction
from direg_core.training import pseudo_labels as pl
from direg_core.training.augment import transformed_scan
from direg_core.training.data import PairData, StudentPair, batch_indices, pair_rng, step_rng
from direg_core.training.logging import StepStats
from direg_core.transforms import invert
from direg_core.voxelize import Voxels

RegistrarFactory = Callable[[DiregConfig, nn.Module, str], Any]


@dataclass
class LabelledBatch:
    """The teacher's half of a step, handed to the student's half."""

    students: list[StudentPair]
    positives: list[np.ndarray]
    # Per pair, pairs a rival pose would make positives (``train.rival_negatives``; else empty).
    negatives: list[np.ndarray]
    rng: np.random.Generator  # the step's generator, part-used by augmentation; the loss goes on
    stats: StepStats


def next_chunk_size(batch: int, kept: int, labelled: int, usable: int) -> int:
    """Candidates to label next: a whole batch first, then as many as the step's usable share so
    far says the batch still needs. Labelling costs per pair (a radar forward ~12 ms plus ~10 ms
    per pair on one core, RANSAC and augmentation per pair), so the extra chunk that a short one
    sometimes leads to costs little (docs/RESULTS.md, 2026-12-20)."""
    if labelled == 0 or usable == 0:
        return batch
    return min(batch, math.ceil((batch - kept) * labelled / usable))


T = TypeVar("T")


def first_usable(
    idx: np.ndarray,
    batch: int,
    accept_all: bool,
    label_chunk: Callable[[np.ndarray], tuple[list[T], list[pl.PoseLabel]]],
) -> tuple[list[tuple[T, pl.PoseLabel]], list[pl.PoseLabel]]:
    """Label ``idx`` in order, a chunk at a time (``next_chunk_size``), until ``batch`` of them
    are usable and preferred (or any, with ``accept_all``): the kept (item, label) pairs and
    every label made. Where all of ``idx`` gives fewer, its usable second choices
    (``PoseLabel.preferred`` False) fill the batch in order. The same pairs as labelling all of
    ``idx`` and keeping the first ones, for less teacher time."""
    kept: list[tuple[T, pl.PoseLabel]] = []
    spare: list[tuple[T, pl.PoseLabel]] = []
    made: list[pl.PoseLabel] = []
    start = usable = 0
    while start < len(idx) and len(kept) < batch:
        size = next_chunk_size(batch, len(kept), len(made), usable)
        items, labels = label_chunk(idx[start : start + size])
        start += size
        made += labels
        usable += sum(lab.usable and lab.preferred for lab in labels)
        for item, lab in zip(items, labels, strict=True):
            if accept_all or (lab.usable and lab.preferred):
                if len(kept) < batch:
                    kept.append((item, lab))
            elif lab.usable:
                spare.append((item, lab))
    return kept + spare[: batch - len(kept)], made


class StepLabeller:
    """``labeller(step, registrar)``: the labelled batch of ``step`` for ``cfg.train.mode``.

    ``pool``: candidates per step in batches (``label_pool``; 1 for supervised, whose labels are
    never refused). ``sgp_labels``: the current labelling round's poses (sgp mode, set by the
    trainer).
    """

    def __init__(
        self,
        cfg: DiregConfig,
        mode: str,
        data: PairData,
        pool: int,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        self.cfg, self.mode, self.data, self.pool = cfg, mode, data, pool
        self.rank, self.world_size = rank, world_size
        self.draw = cfg.train.batch_size * pool
        self.tau2 = cfg.train.positive_threshold_voxels * cfg.voxel.voxel_size
        self.excl = cfg.train.neg_exclusion_voxels * cfg.voxel.voxel_size
        self.sgp_labels: list[pl.PoseLabel] | None = None

    def __call__(self, step: int, registrar: Any) -> LabelledBatch:
        tc = self.cfg.train
        stats = StepStats()
        idx = batch_indices(step, len(self.data), self.draw, tc.seed, self.rank, self.world_size)
        rng = step_rng(tc.seed, step, self.rank)

        def label_chunk(chunk: np.ndarray) -> tuple[list[StudentPair], list[pl.PoseLabel]]:
            with stats.timer("data"):
                chunk_students = [
                    self.data.student_pair(int(i), pair_rng(tc.seed, step, int(i))) for i in chunk
                ]
            return chunk_students, self.labels(chunk, chunk_students, stats, registrar)

        kept, candidates = first_usable(idx, tc.batch_size, self.pool == 1, label_chunk)
        students = [s for s, _ in kept]
        labels = [lab for _, lab in kept]
        with stats.timer("data"):
            positives = [
                pl.positive_pairs(
                    s.source_orig,
                    s.target_orig,
                    lab.T_target_from_source,
                    self.tau2,
                    tc.max_positives_per_voxel,
                )
                if lab.usable
                else np.zeros((0, 2), np.int64)
                for s, lab in zip(students, labels)
            ]
            negatives = [
                pl.rival_negatives(
                    s.source_orig,
                    s.target_orig,
                    lab.T_target_from_source,
                    lab.T_rivals,
                    self.tau2,
                    self.excl,
                )
                if tc.rival_negatives and lab.usable and lab.T_rivals
                else np.zeros((0, 2), np.int64)
                for s, lab in zip(students, labels)
            ]
        stats.record_labels(candidates, labels, positives, tc.teacher_views > 1)
        if tc.rival_negatives and negatives:  # none when the pool kept no pair
            stats.values["rival_negatives_per_pair"] = float(np.mean([len(n) for n in negatives]))
        return LabelledBatch(students, positives, negatives, rng, stats)

    def labels(
        self, idx: np.ndarray, students: Sequence[StudentPair], stats: StepStats, registrar: Any
    ) -> list[pl.PoseLabel]:
        """Pseudo-poses (original frames) of the pairs ``idx``, from this mode's label source."""
        pairs = [self.data.pairs[i] for i in idx]
        if self.mode == "supervised":
            return self.supervised_labels(idx, students, stats, registrar)
        if self.mode == "sgp":
            assert self.sgp_labels is not None
            return [self.sgp_labels[i] for i in idx]
        # shared mode: the registrar's model is the student, left in train mode by its step
        registrar.model.eval()
        tc = self.cfg.train
        cycle = tc.label_max_cycle_m > 0 or tc.label_max_cycle_deg > 0
        amb = tc.label_max_ambiguity  # poses this gate refuses need no reverse registration
        with stats.timer("teacher"):
            if self.mode == "teacher_aug":
                # Each augmented cloud is rotated and centred on its own: no prior relates them.
                aug = [
                    ScanPair(
                        transformed_scan(p.source, s.T_aug_source),
                        transformed_scan(p.target, s.T_aug_target),
                        np.eye(4),
                        prior_known=False,
                    )
                    for p, s in zip(pairs, students)
                ]
                regs = registrar.register_many(
                    aug,
                    voxels=[(s.source, s.target) for s in students],
                    check_cycle=cycle,
                    ambiguity_cutoff=amb,
                )
                labels = pl.registration_labels(regs)
                for lab, s in zip(labels, students):
                    lab.T_target_from_source = pl.map_pose_from_augmented(
                        lab.T_target_from_source, s.T_aug_source, s.T_aug_target
                    )
                    lab.T_rivals = tuple(
                        pl.map_pose_from_augmented(T, s.T_aug_source, s.T_aug_target)
                        for T in lab.T_rivals
                    )
            else:
                regs = registrar.register_many(
                    pairs,
                    voxels=[self.data.teacher_voxels(i) for i in idx],
                    check_cycle=cycle,
                    ambiguity_cutoff=amb,
                )
                labels = pl.registration_labels(regs)
        stats.add_registrations(regs)
        return [
            pl.prefer_agreeing_views(
                pl.gate_label(
                    lab,
                    tc.min_label_inlier_ratio,
                    tc.label_max_cycle_m,
                    tc.label_max_cycle_deg,
                    tc.label_max_ambiguity,
                ),
                tc.label_max_disagreeing_views,
            )
            for lab in labels
        ]

    def supervised_labels(
        self, idx: np.ndarray, students: Sequence[StudentPair], stats: StepStats, registrar: Any
    ) -> list[pl.PoseLabel]:
        """Ground-truth labels; with ``train.rival_negatives`` (the strong supervised reference)
        each also carries the poses the model's own RANSAC found that ground truth calls wrong,
        so supervised gets the negatives direg's rivals give it, exactly instead of estimated."""
        pairs = [self.data.pairs[i] for i in idx]
        labels = [pl.PoseLabel(p.T_gt) for p in pairs]
        if not self.cfg.train.rival_negatives:
            return labels
        registrar.model.eval()  # the student; its training half sets train mode again
        with stats.timer("teacher"):
            regs = registrar.register_many(pairs, voxels=[self.data.teacher_voxels(i) for i in idx])
        stats.add_registrations(regs)
        rc = self.cfg.ransac
        for lab, reg, s in zip(labels, regs, students):
            found = (reg.T_target_from_source, *reg.T_rivals_target_from_source)
            lab.T_rivals = pl.ground_truth_rivals(
                lab.T_target_from_source, s.source_orig, found, rc.distinct_m, rc.distinct_deg
            )
        return labels


@dataclass
class LabellerSpec:
    """What a labelling process needs to rebuild the trainer's ``StepLabeller`` and registrar
    around its own copy of the teacher (picklable: the pairs, not the trainer's caches)."""

    cfg: DiregConfig
    mode: str
    pairs: Sequence[ScanPair]  # a list, or StorePairs (pickled as its store path)
    pool: int
    registrar_factory: RegistrarFactory
    device: str
    rank: int = 0
    world_size: int = 1

    def build(self, model: nn.Module) -> tuple[StepLabeller, Any]:
        """(labeller, registrar around ``model``), caching voxels as the trainer's do."""
        registrar = self.registrar_factory(self.cfg, model, self.device)
        data = PairData(
            self.pairs, self.cfg, voxelize_pair=getattr(registrar, "voxelize_pair", None)
        )
        labeller = StepLabeller(self.cfg, self.mode, data, self.pool, self.rank, self.world_size)
        return labeller, registrar


# SGP's verifier radius: its fitness is open3d's, the share of source points within
# 1.4 voxels of a target point after the pose (SGP's code: voxel_size * 1.4).
SGP_FITNESS_RADIUS_VOXELS = 1.4


def sgp_fitness(
    label: pl.PoseLabel, T_prior: np.ndarray, voxels: tuple[Voxels, Voxels], cfg: DiregConfig
) -> float:
    """SGP's fitness of one label: the share of the pair's source voxels (prior frame, as the
    teacher sees them) within ``SGP_FITNESS_RADIUS_VOXELS`` of a target voxel under it."""
    d = cfg.voxel.dim
    src, tgt = voxels
    T = label.T_target_from_source @ invert(T_prior)  # prior frame -> target
    radius = SGP_FITNESS_RADIUS_VOXELS * cfg.voxel.voxel_size
    return overlap_fraction(src.points[:, :d], tgt.points[:, :d], T, radius)


def sgp_round_labels(
    data: PairData, registrar: Any, teacher: nn.Module, cfg: DiregConfig, first: bool
) -> tuple[list[pl.PoseLabel], np.ndarray]:
    """One SGP labelling round over every training pair: FPFH + RANSAC the first time, then the
    current model through ``registrar``, a batch at a time; with each label's ``sgp_fitness``."""
    n = len(data)
    labels: list[pl.PoseLabel] = []
    fitness: list[float] = []
    if not first:
        teacher.eval()
    B = 1 if first else cfg.train.batch_size
    for s in range(0, n, B):
        ids = range(s, min(n, s + B))
        pairs = [data.pairs[i] for i in ids]
        voxels = [data.teacher_voxels(i) for i in ids]
        if first:
            got = [pl.fpfh_label(p.T_prior, *v, cfg) for p, v in zip(pairs, voxels, strict=True)]
        else:
            got = pl.registration_labels(registrar.register_many(pairs, voxels=voxels))
        labels += got
        fitness += [
            sgp_fitness(lab, p.T_prior, v, cfg)
            for lab, p, v in zip(got, pairs, voxels, strict=True)
        ]
    return labels, np.asarray(fitness, float)
