"""FCGF ResUNetBN2C on the pure-torch sparse conv, in D = 2 or 3.

Layout (FCGF ``ResUNet2`` with BN, channels from ``ModelConfig``; E = encoder, T = decoder):
  conv1 k5 s1 in->E1, BN, block           -> s1 (stride 1)
  conv2 k3 s2 E1->E2, BN, block           -> s2
  conv3 k3 s2 E2->E3, BN, block           -> s4
  conv4 k3 s2 E3->E4, BN, block           -> s8
  conv4_tr k3 up E4->T4, BN, block, ReLU, cat s4
  conv3_tr k3 up (T4+E3)->T3, BN, block, ReLU, cat s2
  conv2_tr k3 up (T3+E2)->T2, BN, block, ReLU, cat s1
  conv1_tr k1 (T2+E1)->T1, ReLU; final k1 T1->out (bias); L2-normalise.
Every block is a BasicBlock (conv-BN-ReLU-conv-BN + identity, ReLU).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from direg_core.config import DiregConfig, ModelConfig, in_channels
from direg_core.errors import DiregInputError
from direg_core.sparse import BatchNorm, SparseConv, SparseTensor, add, cat, l2_normalize, relu


def conv_bn(conv: SparseConv, norm: BatchNorm, x: SparseTensor) -> SparseTensor:
    """``norm(conv(x))``; in inference (BN on its running statistics, no autograd) one conv with
    the BN folded into its weight and bias: 21 BN calls fewer per forward (a radar cloud with its
    kernel maps cached, best of 6 interleaved passes on one core: 3.67 against 3.30 ms)."""
    if norm.training or torch.is_grad_enabled():
        return norm(conv(x))
    return conv(x, norm.folded(conv.weight, conv.bias))


class BasicBlock(nn.Module):
    """ResNet basic block at a fixed stride: two submanifold 3^D convs and an identity skip."""

    def __init__(self, channels: int, dim: int, bn_momentum: float) -> None:
        super().__init__()
        self.conv1 = SparseConv(channels, channels, 3, dim=dim)
        self.norm1 = BatchNorm(channels, momentum=bn_momentum)
        self.conv2 = SparseConv(channels, channels, 3, dim=dim)
        self.norm2 = BatchNorm(channels, momentum=bn_momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = relu(conv_bn(self.conv1, self.norm1, x))
        out = conv_bn(self.conv2, self.norm2, out)
        return relu(add(out, x))


class _Stage(nn.Module):
    """conv (strided, transposed or submanifold) -> BN -> BasicBlock."""

    def __init__(
        self,
        cin: int,
        cout: int,
        kernel: int,
        stride: int,
        transposed: bool,
        dim: int,
        bn_momentum: float,
    ) -> None:
        super().__init__()
        self.conv = SparseConv(cin, cout, kernel, stride=stride, dim=dim, transposed=transposed)
        self.norm = BatchNorm(cout, momentum=bn_momentum)
        self.block = BasicBlock(cout, dim, bn_momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.block(conv_bn(self.conv, self.norm, x))


class ResUNet(nn.Module):
    """FCGF ResUNetBN2C: ``forward(SparseTensor) -> (M, out_channels)`` rows aligned with input."""

    def __init__(self, in_channels: int, dim: int, cfg: ModelConfig) -> None:
        super().__init__()
        if dim not in (2, 3):
            raise DiregInputError(f"ResUNet dim must be 2 or 3, got {dim}")
        if len(cfg.encoder_channels) != 4 or len(cfg.decoder_channels) != 4:
            raise DiregInputError(
                "model.encoder_channels and model.decoder_channels need 4 entries "
                f"each, got {cfg.encoder_channels} and {cfg.decoder_channels}"
            )
        e1, e2, e3, e4 = cfg.encoder_channels
        t1, t2, t3, t4 = cfg.decoder_channels
        m = cfg.bn_momentum
        self.dim = dim
        self.in_channels = in_channels
        self.normalize_feature = cfg.normalize_feature
        self.enc1 = _Stage(in_channels, e1, cfg.conv1_kernel_size, 1, False, dim, m)
        self.enc2 = _Stage(e1, e2, 3, 2, False, dim, m)
        self.enc3 = _Stage(e2, e3, 3, 2, False, dim, m)
        self.enc4 = _Stage(e3, e4, 3, 2, False, dim, m)
        self.dec4 = _Stage(e4, t4, 3, 2, True, dim, m)
        self.dec3 = _Stage(t4 + e3, t3, 3, 2, True, dim, m)
        self.dec2 = _Stage(t3 + e2, t2, 3, 2, True, dim, m)
        self.conv1_tr = SparseConv(t2 + e1, t1, 1, dim=dim)
        self.final = SparseConv(t1, cfg.out_channels, 1, dim=dim, bias=True)

    def forward(self, x: SparseTensor) -> Tensor:
        if x.stride != 1:
            raise DiregInputError(f"ResUNet input must be a stride-1 tensor, got stride {x.stride}")
        # Each encoder block ends in a ReLU, so FCGF's extra ReLU after it is the identity: omitted.
        s1 = self.enc1(x)
        s2 = self.enc2(s1)
        s4 = self.enc3(s2)
        s8 = self.enc4(s4)
        out = relu(self.dec4(s8))
        out = relu(self.dec3(cat(out, s4)))
        out = relu(self.dec2(cat(out, s2)))
        out = relu(self.conv1_tr(cat(out, s1)))
        feats = self.final(out).feats
        return l2_normalize(feats) if self.normalize_feature else feats


def build_model(cfg: DiregConfig) -> ResUNet:
    """The network for this config: input channels and D from ``cfg.voxel``."""
    return ResUNet(in_channels(cfg.voxel), cfg.voxel.dim, cfg.model)
