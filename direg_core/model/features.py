"""Per-voxel descriptors of clouds: one batched network forward, split back per cloud."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from direg_core.sparse.tensor import batch_voxels, split_rows
from direg_core.voxelize import Voxels


def extract_features(
    model: nn.Module,
    voxels: Sequence[Voxels],
    device: torch.device | str,
    grad: bool = False,
    norm_groups: Sequence[int] = (),
) -> list[Tensor]:
    """Descriptors (M_i, out) of each cloud, row-aligned with its ``Voxels``, on ``device``.

    One forward over the whole batch. Without ``grad`` it runs in ``torch.inference_mode``
    (no autograd bookkeeping per op: 13 % of a radar cloud's forward on one core), so the
    descriptors are inference tensors: read them, but do not modify them in place or feed them
    to autograd. The model's train/eval mode is the caller's (BatchNorm in train mode mixes
    statistics across the batch, or across each of ``norm_groups``' groups of consecutive
    clouds, see ``batch_voxels``).
    """
    x = batch_voxels(voxels, device, norm_groups)
    with torch.enable_grad() if grad else torch.inference_mode():
        out = model(x)
    return split_rows(out, x.cache.batch_sizes)
