"""Pure-torch sparse convolution (MinkowskiEngine semantics) on integer voxel grids, D = 2 or 3."""

from direg_core.sparse.conv import SparseConv, sparse_conv
from direg_core.sparse.kernel_map import KernelMap, kernel_offsets
from direg_core.sparse.norm import BatchNorm, ReLU, add, l2_normalize, relu
from direg_core.sparse.tensor import CoordinateCache, SparseTensor, batch_voxels, cat, split_rows

__all__ = [
    "SparseConv",
    "sparse_conv",
    "KernelMap",
    "kernel_offsets",
    "BatchNorm",
    "ReLU",
    "add",
    "l2_normalize",
    "relu",
    "CoordinateCache",
    "SparseTensor",
    "batch_voxels",
    "cat",
    "split_rows",
]
