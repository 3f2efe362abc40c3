"""Sparse tensor: integer voxel coordinates with per-voxel features, plus a per-batch map cache.

Coordinates follow MinkowskiEngine: ``coords`` (M, 1 + D) int64 is ``[batch, x, y(, z)]`` in
stride-1 voxel units, and a tensor at stride ``s`` has spatial coordinates that are multiples of
``s``. Every tensor derived from one input batch shares one :class:`CoordinateCache`, so the decoder
finds the encoder's coordinate sets and kernel maps instead of rebuilding them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from direg_core.errors import DiregInputError

if TYPE_CHECKING:  # import cycle only for type hints
    from direg_core.voxelize import Voxels


@dataclass(eq=False)
class CoordinateCache:
    """Coordinate sets per stride and kernel maps per (stride, kernel, dilation, kind) of one batch.

    ``coords[s]`` is the (M_s, 1 + D) coordinate set at stride ``s`` (row order defines the rows of
    every tensor at that stride); ``kernel_maps`` holds what is derived from them, filled lazily by
    key: kernel maps and coordinate indexes (``sparse.kernel_map``), group rows (``group_rows``).
    ``batch_sizes`` are the per-cloud row counts of the stride-1 set (rows are grouped by cloud).
    ``norm_groups`` are the cloud counts of consecutive groups that BatchNorm normalises apart
    (``()``: the whole batch is one group); see :meth:`group_rows`.
    """

    coords: dict[int, Tensor] = field(default_factory=dict)
    kernel_maps: dict[tuple[Any, ...], Any] = field(default_factory=dict)
    batch_sizes: tuple[int, ...] = ()
    norm_groups: tuple[int, ...] = ()

    @property
    def dim(self) -> int:
        """Spatial dimension D."""
        return next(iter(self.coords.values())).shape[1] - 1

    def group_rows(self, stride: int) -> list[int]:
        """Row counts of the ``norm_groups`` in the set at ``stride`` (cached: one host sync per
        stride). Every set is sorted by batch index first, so a group's rows are consecutive."""
        key = ("norm_groups", stride)
        if key not in self.kernel_maps:
            per_cloud = torch.bincount(self.coords[stride][:, 0], minlength=len(self.batch_sizes))
            ends = torch.cumsum(torch.tensor(self.norm_groups), 0)
            bounds = torch.cumsum(per_cloud, 0)[ends - 1].tolist()
            self.kernel_maps[key] = [b - a for a, b in zip([0] + bounds[:-1], bounds)]
        rows: list[int] = self.kernel_maps[key]
        return rows


@dataclass(eq=False)
class SparseTensor:
    """Features on a sparse integer grid.

    ``coords`` (M, 1 + D) int64 ``[batch, x, ...]`` (multiples of ``stride``), ``feats`` (M, C),
    ``stride`` the tensor stride, ``cache`` shared by every tensor derived from the same batch.
    """

    coords: Tensor
    feats: Tensor
    stride: int = 1
    cache: CoordinateCache = field(default_factory=CoordinateCache)

    def __post_init__(self) -> None:
        if self.coords.ndim != 2 or self.coords.dtype != torch.int64:
            raise DiregInputError(
                f"SparseTensor coords must be a (M, 1+D) int64 tensor, got "
                f"{tuple(self.coords.shape)} {self.coords.dtype}"
            )
        # shape[0], not len(): Tensor.__len__ is a Python-level call, and this runs per layer
        if self.feats.ndim != 2 or self.feats.shape[0] != self.coords.shape[0]:
            raise DiregInputError(
                f"SparseTensor feats must be (M={len(self.coords)}, C), got "
                f"{tuple(self.feats.shape)}"
            )
        # A fresh tensor registers its own coordinates; derived tensors arrive with them cached.
        cached = self.cache.coords.setdefault(self.stride, self.coords)
        if cached is not self.coords and cached.shape != self.coords.shape:
            raise DiregInputError(
                f"coords at stride {self.stride} do not match the cache's "
                f"({tuple(self.coords.shape)} vs {tuple(cached.shape)})"
            )

    @property
    def dim(self) -> int:
        """Spatial dimension D."""
        return self.coords.shape[1] - 1

    @property
    def device(self) -> torch.device:
        return self.feats.device

    def __len__(self) -> int:
        return len(self.coords)

    def replace(self, feats: Tensor) -> SparseTensor:
        """Same coordinates and cache, new features (what every point-wise layer returns)."""
        return SparseTensor(self.coords, feats, self.stride, self.cache)


def cat(*tensors: SparseTensor) -> SparseTensor:
    """Channel-wise concatenation of tensors on the same coordinate set (UNet skip links)."""
    first = tensors[0]
    for t in tensors[1:]:
        if t.cache is not first.cache or t.stride != first.stride:
            raise DiregInputError(
                "cat needs tensors of one batch at one stride "
                f"(strides {[x.stride for x in tensors]})"
            )
    return first.replace(torch.cat([t.feats for t in tensors], dim=1))


def batch_voxels(
    voxels: Sequence[Voxels],
    device: torch.device | str = "cpu",
    norm_groups: Sequence[int] = (),
) -> SparseTensor:
    """Concatenate voxelised clouds into one SparseTensor with a leading batch index.

    Row order is the concatenation of each ``Voxels``' rows, so :func:`split_rows` with
    ``[len(v) for v in voxels]`` (or ``tensor.cache.batch_sizes``) splits outputs back.
    ``norm_groups`` (cloud counts, summing to ``len(voxels)``) makes BatchNorm in train mode
    normalise each group of consecutive clouds on its own, as separate forwards would.
    """
    if len(voxels) == 0:
        raise DiregInputError("batch_voxels needs at least one Voxels")
    if norm_groups and (sum(norm_groups) != len(voxels) or min(norm_groups) < 1):
        raise DiregInputError(
            f"norm_groups {list(norm_groups)} must be positive cloud counts summing to the "
            f"batch's {len(voxels)} clouds"
        )
    dims = {v.coords.shape[1] for v in voxels}
    chans = {v.features.shape[1] for v in voxels}
    if len(dims) != 1 or len(chans) != 1:
        raise DiregInputError(
            f"clouds in one batch must share D and C; got D {sorted(dims)}, C {sorted(chans)}"
        )
    sizes = tuple(len(v) for v in voxels)
    if 0 in sizes:
        raise DiregInputError(f"cloud {sizes.index(0)} of the batch has no voxels")
    batch = np.repeat(np.arange(len(voxels), dtype=np.int64), sizes)
    coords = np.concatenate([batch[:, None], np.concatenate([v.coords for v in voxels])], axis=1)
    feats = np.concatenate([v.features for v in voxels]).astype(np.float32, copy=False)
    cache = CoordinateCache(batch_sizes=sizes, norm_groups=tuple(norm_groups))
    return SparseTensor(
        torch.as_tensor(coords, dtype=torch.int64, device=device),
        torch.as_tensor(feats, device=device),
        1,
        cache,
    )


def split_rows(rows: Tensor, sizes: Sequence[int]) -> list[Tensor]:
    """Split a row-aligned (M, ...) output into per-cloud pieces of ``sizes`` rows."""
    if sum(sizes) != len(rows):
        raise DiregInputError(f"cannot split {len(rows)} rows into clouds of {list(sizes)} rows")
    return list(torch.split(rows, list(sizes), dim=0))
