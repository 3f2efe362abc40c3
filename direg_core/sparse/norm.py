"""Point-wise layers on a SparseTensor: they transform ``feats`` and keep coords and cache."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from direg_core.errors import DiregInputError
from direg_core.sparse.tensor import SparseTensor


class BatchNorm(nn.Module):
    """BatchNorm over all voxels of the batch (``nn.BatchNorm1d`` on feats), as MinkowskiBatchNorm.

    ``momentum`` has torch's meaning (weight of the new batch statistic in the running average).
    """

    def __init__(self, num_features: int, momentum: float = 0.1, eps: float = 1e-5) -> None:
        super().__init__()
        self.bn = nn.BatchNorm1d(num_features, eps=eps, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if self.training and len(x) < 2:
            # Batch statistics of a single voxel are undefined (torch raises); a coarse level of
            # a tiny cloud can have one voxel, so use the running statistics, without updating them.
            bn = self.bn
            return x.replace(
                F.batch_norm(
                    x.feats, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps
                )
            )
        return x.replace(self.bn(x.feats))


class ReLU(nn.Module):
    """Element-wise ReLU on features."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(F.relu(x.feats))


def relu(x: SparseTensor) -> SparseTensor:
    """Functional ReLU on a SparseTensor."""
    return x.replace(F.relu(x.feats))


def add(a: SparseTensor, b: SparseTensor) -> SparseTensor:
    """Element-wise sum of two tensors on the same coordinate set (residual links)."""
    if a.cache is not b.cache or a.stride != b.stride:
        raise DiregInputError("add needs two tensors of one batch at one stride")
    return a.replace(a.feats + b.feats)


def l2_normalize(feats: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Row-wise L2 normalisation as FCGF (``x / (||x|| + eps)``)."""
    return feats / (feats.norm(p=2, dim=1, keepdim=True) + eps)
