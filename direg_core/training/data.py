"""Per-pair inputs of a training step: cached where they do not depend on augmentation.

What a step needs per pair: the teacher's voxels (each scan in its own frame, the source's
points moved by ``T_prior``: exactly what ``Registrar.voxelize_pair`` makes, so they are cached and
handed to ``register_many``), the network input channels of each scan (cached), and the student's
augmented voxels (drawn fresh every step, with the original-frame coordinates of every kept
point so pseudo-labels are exact).

Data order and randomness are functions of (seed, epoch) and (seed, step) only, so a run resumed
at any step draws the same batches, augmentations and loss samples as the run it continues.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from direg_core.cloud import Scan, ScanPair
from direg_core.config import DiregConfig
from direg_core.training.augment import augment_points
from direg_core.voxelize import Voxels, input_features, voxelize_points
from direg_core.voxelize import voxelize_pair as voxelize_pair_of


@dataclass
class StudentPair:
    """The student's view of one pair: augmented voxels plus the maps back to the originals.

    ``source`` / ``target`` are voxelised *after* augmentation; ``T_aug_*`` are the
    ``T_aug_from_orig`` 4x4s; ``*_orig`` (M, D) the kept points in the scans' own frames.
    """

    source: Voxels
    target: Voxels
    T_aug_source: np.ndarray
    T_aug_target: np.ndarray
    source_orig: np.ndarray
    target_orig: np.ndarray


def steps_per_epoch(num_pairs: int, batch_size: int) -> int:
    """Full batches per epoch (the last partial batch is dropped, as FCGF's loader does)."""
    return max(1, num_pairs // batch_size)


def epoch_order(num_pairs: int, seed: int, epoch: int) -> np.ndarray:
    """The shuffled pair order of ``epoch`` (a pure function of seed and epoch)."""
    return np.random.default_rng([seed, epoch, 0xDA7A]).permutation(num_pairs)


def batch_indices(
    step: int, num_pairs: int, batch_size: int, seed: int, rank: int = 0, world_size: int = 1
) -> np.ndarray:
    """Pair indices of global ``step`` for ``rank`` of ``world_size``: rows
    ``rank * B : (rank + 1) * B`` of the step's global batch of ``world_size * B`` pairs (epoch =
    step // steps_per_epoch over the global batch). One rank with batch 2B draws exactly the pairs
    two ranks with batch B draw together."""
    total = batch_size * world_size
    spe = steps_per_epoch(num_pairs, total)
    epoch, k = divmod(step, spe)
    order = epoch_order(num_pairs, seed, epoch)
    return order[k * total : (k + 1) * total][rank * batch_size : (rank + 1) * batch_size]


def step_rng(seed: int, step: int, rank: int = 0) -> np.random.Generator:
    """The generator of the loss sampling of one step (one per rank)."""
    return np.random.default_rng([seed, step, 0x57E9] + ([rank] if rank else []))


def pair_rng(seed: int, step: int, pair: int) -> np.random.Generator:
    """The generator of one pair's augmentation at one step: the same whichever rank, batch
    position or labelling process draws it."""
    return np.random.default_rng([seed, step, 0xA06, pair])


class PairData:
    """Training or validation pairs with their augmentation-independent inputs cached.

    ``max_cached_pairs`` bounds the teacher-voxel cache (least recently used out): radar pairs are
    small, but 3DMatch fragments are ~30k voxels each. ``pairs``: a list, or a sequence that
    reads its pairs when indexed (``StorePairs``).
    """

    def __init__(
        self,
        pairs: Sequence[ScanPair],
        cfg: DiregConfig,
        max_cached_pairs: int = 4096,
        voxelize_pair: Callable[[ScanPair], tuple[Voxels, Voxels]] | None = None,
    ):
        # A list is copied; any other sequence (a store's ``StorePairs``) is kept as it is, so
        # its scans are read when a step asks for them and never all held at once.
        self.pairs: Sequence[ScanPair] = list(pairs) if isinstance(pairs, list) else pairs
        self._cache_features = isinstance(pairs, list)
        self.cfg = cfg
        self.dim = cfg.voxel.dim
        self.max_cached_pairs = max_cached_pairs
        # The trainer passes its teacher's Registrar.voxelize_pair, so the cache holds exactly
        # its voxels; without one, the teacher's frame (train.teacher_source_frame) all the same.
        self._voxelize_pair = voxelize_pair or (
            lambda p: voxelize_pair_of(p, cfg.voxel, cfg.train.teacher_source_frame)
        )
        self._teacher: OrderedDict[int, tuple[Voxels, Voxels]] = OrderedDict()
        self._features: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.pairs)

    def features(self, scan: Scan) -> np.ndarray:
        """The scan's (N, C) network input channels (scans are shared by pairs: cached by object
        where the scans live as long as the pairs, computed afresh for scans read from disk)."""
        if not self._cache_features:
            return input_features(scan, self.cfg.voxel)
        key = id(scan)
        f = self._features.get(key)
        if f is None:
            f = self._features[key] = input_features(scan, self.cfg.voxel)
        return f

    def teacher_voxels(self, idx: int) -> tuple[Voxels, Voxels]:
        """The pair's teacher voxels (``Registrar.voxelize_pair``'s), cached."""
        hit = self._teacher.get(idx)
        if hit is not None:
            self._teacher.move_to_end(idx)
            return hit
        vox = self._voxelize_pair(self.pairs[idx])
        self._teacher[idx] = vox
        if len(self._teacher) > self.max_cached_pairs:
            self._teacher.popitem(last=False)
        return vox

    def _student_cloud(
        self, scan: Scan, rng: np.random.Generator
    ) -> tuple[Voxels, np.ndarray, np.ndarray]:
        pts, T = augment_points(scan.points, self.dim, self.cfg.train.augment, rng)
        vox = voxelize_points(pts[:, : self.dim], self.features(scan), self.cfg.voxel.voxel_size)
        return vox, T, scan.points[vox.kept, : self.dim]

    def student_pair(self, idx: int, rng: np.random.Generator) -> StudentPair:
        """Fresh augmentation of both scans of pair ``idx`` (each its own rotation, as FCGF)."""
        p = self.pairs[idx]
        sv, Ts, so = self._student_cloud(p.source, rng)
        tv, Tt, to = self._student_cloud(p.target, rng)
        return StudentPair(sv, tv, Ts, Tt, so, to)
