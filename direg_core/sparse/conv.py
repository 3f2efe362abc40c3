"""Sparse convolution in pure torch: gather -> per-tap matmul -> scatter-add, any D, any device.

Weights are (K^D, C_in, C_out), tap ``k`` in the raveled order of a dense ``torch.conv{D}d``
kernel (see ``kernel_map.kernel_offsets``), so
``dense.permute(2, ..., 1, 0).reshape(K^D, Cin, Cout)`` converts a dense conv weight (and
``permute(2, ..., 0, 1)`` a dense transposed-conv weight).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from direg_core.errors import DiregInputError
from direg_core.sparse.kernel_map import (
    KernelMap,
    strided_map,
    submanifold_map,
    transposed_map,
    transposed_submanifold_map,
)
from direg_core.sparse.tensor import SparseTensor

# Taps are applied in runs of at most this many pairs: one gather and one scatter-add per run, a
# matmul per tap on its slice. A radar cloud's map is one run (per-op overhead sets its time: 4.24
# against 4.99 ms a cloud with a gather and a scatter per tap); the bound keeps the transient copy
# of a big 3-D cloud's map at 32 MB for 128 channels.
_RUN_PAIRS = 1 << 16


def _forward(feats: Tensor, weight: Tensor, kmap: KernelMap, bias: Tensor | None = None) -> Tensor:
    """out[o] = bias + sum over taps k and pairs (i, o) of feats[i] @ weight[k]."""
    if kmap.identity is not None:
        # The centre tap of a submanifold conv touches every row once, in order: a plain matmul
        # that also initialises the output (no zero fill, no scatter), the bias added in the GEMM.
        w = weight[kmap.identity]
        out = feats @ w if bias is None else torch.addmm(bias, feats, w)
    elif bias is None:
        out = feats.new_zeros((kmap.n_out, weight.shape[2]))
    else:
        out = bias.expand(kmap.n_out, weight.shape[2]).clone()
    taps = weight.unbind(0)  # views made once: per-op overhead sets a small cloud's time
    for run in kmap.chunks(_RUN_PAIRS):
        rows = feats.index_select(0, run.in_idx)
        y = rows.new_empty((rows.shape[0], weight.shape[2]))
        for k, r, o in zip(run.offsets, rows.split(run.sizes), y.split(run.sizes)):
            torch.mm(r, taps[k], out=o)
        out.index_add_(0, run.out_idx, y)  # an output row of several taps sums them
    return out


class _SparseConvFunction(torch.autograd.Function):
    """Custom backward: saves only the input, never the gathered copies that plain autograd
    would keep (K^D x pairs x C floats), and gathers each run's gradient rows once for both the
    input and the weight gradient."""

    @staticmethod
    def forward(ctx, feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
        ctx.kmap = kmap
        ctx.save_for_backward(feats, weight)
        return _forward(feats, weight, kmap)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        feats, weight = ctx.saved_tensors
        kmap: KernelMap = ctx.kmap
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_out = grad_out.contiguous()
        grad_x: Tensor | None = None
        grad_w: Tensor | None = None
        if need_w:
            grad_w = torch.zeros_like(weight)
        if need_x:
            if kmap.identity is not None:
                grad_x = grad_out @ weight[kmap.identity].T
            else:
                grad_x = feats.new_zeros(feats.shape)
        if need_w and kmap.identity is not None:
            assert grad_w is not None  # set above when need_w
            grad_w[kmap.identity] = feats.T @ grad_out
        taps_t = [w.T for w in weight.unbind(0)] if need_x else []
        grad_taps = grad_w.unbind(0) if grad_w is not None else ()
        for run in kmap.chunks(_RUN_PAIRS):
            g = grad_out.index_select(0, run.out_idx)
            g_taps = g.split(run.sizes)
            if need_w:
                rows = feats.index_select(0, run.in_idx)
                for k, r, gk in zip(run.offsets, rows.split(run.sizes), g_taps):
                    torch.mm(r.T, gk, out=grad_taps[k])
            y = g.new_empty((g.shape[0], weight.shape[1])) if need_x else None
            if y is not None:
                for k, gk, o in zip(run.offsets, g_taps, y.split(run.sizes)):
                    torch.mm(gk, taps_t[k], out=o)
                assert grad_x is not None
                grad_x.index_add_(0, run.in_idx, y)
        return grad_x, grad_w, None


def _columns(feats: Tensor, table: Tensor) -> Tensor:
    """(n_out, K * Cin) im2col matrix: every output's K neighbours side by side, zeros where
    absent."""
    padded = torch.cat([feats, feats.new_zeros((1, feats.shape[1]))])
    return padded.index_select(0, table.view(-1)).view(len(table), -1)


class _Im2colConvFunction(torch.autograd.Function):
    """One gather and one GEMM over all taps (absent neighbours multiply a zero row).

    More flops than the gather path (all K taps, present or not) but one big GEMM and no
    scatter in the forward: the faster choice for few input channels (conv1: 1 or 2 channels,
    5^D taps, where the scatter of 32-wide rows dominates).
    """

    @staticmethod
    def forward(ctx, feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
        ctx.kmap = kmap
        ctx.save_for_backward(feats, weight)
        return _columns(feats, kmap.neighbour_table()) @ weight.reshape(-1, weight.shape[2])

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        feats, weight = ctx.saved_tensors
        table = ctx.kmap.neighbour_table()
        grad_out = grad_out.contiguous()
        w2 = weight.reshape(-1, weight.shape[2])
        grad_x = grad_w = None
        if ctx.needs_input_grad[1]:
            # Recomputed rather than saved: the columns are K x larger than the input.
            grad_w = (_columns(feats, table).T @ grad_out).view_as(weight)
        if ctx.needs_input_grad[0]:
            grad_cols = (grad_out @ w2.T).view(-1, feats.shape[1])
            grad_x = feats.new_zeros((len(feats) + 1, feats.shape[1]))
            grad_x.index_add_(0, table.view(-1), grad_cols)
            grad_x = grad_x[:-1]
        return grad_x, grad_w, None


# im2col does K/avg-neighbours more GEMM work than the gather path but no scatter: the faster
# choice only for very few input channels (conv1). Since the gather path runs in runs of taps
# (_RUN_PAIRS), gather beats im2col on small clouds too: 3.70 against 4.01 ms a radar cloud's
# forward on one core.
_IM2COL_MAX_CIN = 4


def _choose_method(kmap: KernelMap, cin: int) -> str:
    return "im2col" if cin <= _IM2COL_MAX_CIN else "gather"


def _inference(
    feats: Tensor, weight: Tensor, kmap: KernelMap, method: str, bias: Tensor | None
) -> Tensor:
    """The forward without an autograd node and with the bias inside the first GEMM: a radar
    cloud's forward is per-op bound on one core (``bench.perf.latency``)."""
    if weight.shape[0] == 1 and kmap.identity == 0:
        return feats @ weight[0] if bias is None else torch.addmm(bias, feats, weight[0])
    if method == "im2col":
        cols = _columns(feats, kmap.neighbour_table())
        w2 = weight.reshape(-1, weight.shape[2])
        return cols @ w2 if bias is None else torch.addmm(bias, cols, w2)
    return _forward(feats, weight, kmap, bias)


def sparse_conv(
    feats: Tensor,
    weight: Tensor,
    kmap: KernelMap,
    method: str = "auto",
    bias: Tensor | None = None,
) -> Tensor:
    """Differentiable sparse conv of (n_in, Cin) ``feats`` with (K, Cin, Cout) ``weight``, plus
    ``bias`` (Cout) where given.

    ``method``: ``"gather"`` (per-tap gather -> matmul -> scatter-add), ``"im2col"`` (one gather,
    one GEMM) or ``"auto"`` (by size; both give the same result to float rounding).
    """
    if method == "auto":
        method = _choose_method(kmap, feats.shape[1])
    elif method not in ("im2col", "gather"):
        raise DiregInputError(f"sparse_conv method must be auto, gather or im2col, got {method!r}")
    if not torch.is_grad_enabled():
        return _inference(feats, weight, kmap, method, bias)
    if weight.shape[0] == 1 and kmap.identity == 0:
        out = feats @ weight[0]  # 1x1 conv: plain autograd matmul
    elif method == "im2col":
        out = _Im2colConvFunction.apply(feats, weight, kmap)
    else:
        out = _SparseConvFunction.apply(feats, weight, kmap)
    return out if bias is None else out + bias


class SparseConv(nn.Module):
    """Sparse convolution on a :class:`SparseTensor` (MinkowskiEngine semantics).

    - ``stride == 1``: submanifold, output coords = input coords (same rows, same order);
    - ``stride > 1``: output at ``floor(c / (s * stride)) * s * stride`` (a new, cached set);
    - ``transposed``: from stride ``s`` back onto the cached finer set at ``s / stride``.
    Odd hypercube kernels; ``weight`` is (kernel_size^dim, in_channels, out_channels).
    ``method`` picks the kernel (see :func:`sparse_conv`); results agree to float rounding.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        dilation: int = 1,
        dim: int = 3,
        transposed: bool = False,
        bias: bool = False,
        method: str = "auto",
    ) -> None:
        super().__init__()
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise DiregInputError(f"SparseConv kernel_size must be odd, got {kernel_size}")
        if stride < 1 or dilation < 1 or dim < 1:
            raise DiregInputError(
                f"SparseConv needs stride, dilation, dim >= 1 (got {stride}, {dilation}, {dim})"
            )
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride, self.dilation = kernel_size, stride, dilation
        self.dim, self.transposed = dim, transposed
        self.method = method  # see sparse_conv; "auto" picks by size
        self.weight = nn.Parameter(torch.empty(kernel_size**dim, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """MinkowskiEngine's default: uniform(+-1/sqrt(fan)), fan over the kernel volume."""
        fan = (self.out_channels if self.transposed else self.in_channels) * self.weight.shape[0]
        bound = 1.0 / math.sqrt(fan)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def kernel_map(self, x: SparseTensor) -> tuple[KernelMap, int]:
        """The (cached) kernel map for input ``x`` and the output tensor stride."""
        k, s, d = self.kernel_size, self.stride, self.dilation
        if self.transposed:
            if s == 1:
                return transposed_submanifold_map(x.cache, x.stride, k, d), x.stride
            if x.stride % s:
                raise DiregInputError(
                    f"transposed conv with stride {s} cannot run on a tensor of stride {x.stride}"
                )
            return transposed_map(x.cache, x.stride, k, s, d), x.stride // s
        if s == 1:
            return submanifold_map(x.cache, x.stride, k, d), x.stride
        return strided_map(x.cache, x.stride, k, s, d), x.stride * s

    def forward(
        self, x: SparseTensor, params: tuple[Tensor, Tensor | None] | None = None
    ) -> SparseTensor:
        """The conv of ``x`` with this module's weight and bias, or with ``params`` (a
        (weight, bias) of this layer's shapes: a BatchNorm folded in, ``BatchNorm.folded``)."""
        if x.dim != self.dim or x.feats.shape[1] != self.in_channels:
            raise DiregInputError(
                f"SparseConv(dim={self.dim}, in={self.in_channels}) got a "
                f"tensor of dim {x.dim} with {x.feats.shape[1]} channels"
            )
        kmap, out_stride = self.kernel_map(x)
        # A transposed map already runs coarse -> fine and tap k keeps weight k (ME convention),
        # so one code path serves every kind.
        weight, bias = (self.weight, self.bias) if params is None else params
        out = sparse_conv(x.feats, weight, kmap, self.method, bias)
        return SparseTensor(x.cache.coords[out_stride], out, out_stride, x.cache)

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"stride={self.stride}, dilation={self.dilation}, dim={self.dim}, "
            f"transposed={self.transposed}, bias={self.bias is not None}"
        )
