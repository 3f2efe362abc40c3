"""Point-wise layers on a SparseTensor: they transform ``feats`` and keep coords and cache."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from direg_core.errors import DiregInputError
from direg_core.sparse.tensor import SparseTensor


class BatchNorm(nn.Module):
    """BatchNorm over all voxels of the batch (``nn.BatchNorm1d`` on feats), as MinkowskiBatchNorm.

    ``momentum`` has torch's meaning (weight of the new batch statistic in the running average).
    In train mode, a batch with ``norm_groups`` (see ``batch_voxels``) is normalised group by
    group, and the running statistics take each group's in turn: the result of one forward per
    group, in one forward (half the per-layer calls for the student's sources and targets).
    """

    def __init__(self, num_features: int, momentum: float = 0.1, eps: float = 1e-5) -> None:
        super().__init__()
        self.bn = nn.BatchNorm1d(num_features, eps=eps, momentum=momentum)
        self._folded: tuple[tuple[tuple[int, int], ...], Tensor, Tensor] | None = None

    def folded(self, weight: Tensor, bias: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """(weight, bias) of a conv with (K, Cin, C) ``weight`` and ``bias`` followed by this BN on
        its running statistics (eval mode): one conv instead of a conv and a BN. Cached until a
        tensor involved changes (an optimiser or EMA step, a load, a move to another device)."""
        bn = self.bn
        parts = [weight, bias, bn.weight, bn.bias, bn.running_mean, bn.running_var]
        key: tuple[tuple[int, int], ...] | None
        try:
            key = tuple([(t._version, t.data_ptr()) for t in parts if t is not None])
        except RuntimeError:  # inference tensors (made in torch.inference_mode) have no version
            key = None
        if key is not None and self._folded is not None and self._folded[0] == key:
            return self._folded[1], self._folded[2]
        assert bn.running_mean is not None and bn.running_var is not None  # tracked by default
        scale = torch.rsqrt(bn.running_var + bn.eps)
        if bn.weight is not None:
            scale = scale * bn.weight
        shift = -bn.running_mean * scale if bias is None else (bias - bn.running_mean) * scale
        if bn.bias is not None:
            shift = shift + bn.bias
        w = weight * scale
        if key is not None:
            self._folded = (key, w, shift)
        return w, shift

    def forget_folded(self) -> None:
        """Drop the cached fold: a tensor changed where its version counter cannot show it
        (another process wrote it in shared memory, ``forget_folded_weights``)."""
        self._folded = None

    def forward(self, x: SparseTensor) -> SparseTensor:
        if self.training and len(x.cache.norm_groups) > 1:
            parts = x.feats.split(x.cache.group_rows(x.stride))
            return x.replace(torch.cat([self._normalise(p) for p in parts]))
        return x.replace(self._normalise(x.feats))

    def _normalise(self, feats: torch.Tensor) -> torch.Tensor:
        if self.training and len(feats) < 2:
            # Batch statistics of a single voxel are undefined (torch raises); a coarse level of
            # a tiny cloud can have one voxel, so use the running statistics, without updating them.
            bn = self.bn
            return F.batch_norm(
                feats, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps
            )
        return self.bn(feats)


def forget_folded_weights(model: nn.Module) -> None:
    """Every BatchNorm of ``model`` folds afresh at its next eval forward. A tensor's version
    counter counts only this process's writes: a labelling process whose shared-memory teacher
    the trainer rewrites would otherwise keep folding its first weights for the whole run."""
    for m in model.modules():
        if isinstance(m, BatchNorm):
            m.forget_folded()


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
