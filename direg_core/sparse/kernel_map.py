"""Coordinate sets per stride and kernel maps, by hashing integer voxel coordinates.

A kernel map lists, for each kernel offset ``k``, the pairs (in_row, out_row) with
``coord_in = coord_out + offset_k * step``: the rows that one dense-conv tap connects. Coordinates
(batch included) are packed into one integer key, linear in the coordinates, so every
(output, offset) query is ``key(out) + key(offset)``, looked up in a dense cell table when the
cloud's box is small and in a vectorised open-addressing hash table otherwise: whole-array torch
ops only, no Python dicts, and it runs on any device. The lookup structure of each coordinate set
(``coord_index.py``) is cached beside the maps, so the maps of one stride share it.

Semantics follow MinkowskiEngine (hypercube kernels, cross-correlation like ``torch.conv*d``):
- submanifold (stride 1): output set = input set, ``step = tensor_stride * dilation``;
- strided (stride t): output set = ``unique(floor(c / (s t)) * s t)``, taps at
  ``offset * s * dilation`` around each output (equals a dense conv with stride t, padding k // 2,
  at the occupied sites);
- transposed: the strided map from the finer cached set, with in and out swapped.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from torch import Tensor

from direg_core.errors import DiregInputError
from direg_core.sparse.coord_index import CoordIndex, coord_index, padded_packer, set_box
from direg_core.sparse.tensor import CoordinateCache

# Queries are built in chunks of at most this many (offset, output) entries, bounding the
# temporary memory of big kernels on big clouds (5^3 taps x 100k voxels would be 100 MB per array).
_QUERY_CHUNK = 1 << 22


def kernel_offsets(kernel_size: int, dim: int, device: torch.device | str = "cpu") -> Tensor:
    """(K^D, D) int64 tap offsets of an odd hypercube kernel, in the raveled order of a dense
    ``torch.conv{D}d`` weight's spatial axes (last axis fastest), so weights convert by reshape."""
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise DiregInputError(f"sparse conv kernel_size must be odd and >= 1, got {kernel_size}")
    r = kernel_size // 2
    grid = list(itertools.product(range(-r, r + 1), repeat=dim))
    return torch.tensor(grid, dtype=torch.int64, device=device).reshape(-1, dim)


class TapChunk(NamedTuple):
    """Consecutive taps of a kernel map: their pairs' input and output rows, each tap's
    ``(offset index, start, end)`` slice of those rows, and the same as offsets and slice sizes
    (the conv splits a run's rows in one call: ``rows.split(sizes)``)."""

    in_idx: Tensor
    out_idx: Tensor
    taps: list[tuple[int, int, int]]
    offsets: list[int]
    sizes: list[int]


def _tap_chunk(in_idx: Tensor, out_idx: Tensor, taps: list[tuple[int, int, int]]) -> TapChunk:
    return TapChunk(in_idx, out_idx, taps, [k for k, _, _ in taps], [b - a for _, a, b in taps])


@dataclass(eq=False)
class KernelMap:
    """Pairs per kernel offset, concatenated in offset order.

    ``in_idx``/``out_idx`` (P,) int64; ``counts[k]`` pairs of offset ``k``. ``identity`` is the
    offset whose pairs are (i, i) for every row (a submanifold centre tap); its pairs are not
    stored, the conv applies that tap as a plain matmul. Within one offset every output and every
    input row occurs at most once (so a tap's rows have one input per output: ``neighbour_table``).
    """

    in_idx: Tensor
    out_idx: Tensor
    counts: list[int]
    n_in: int
    n_out: int
    identity: int | None = None
    _chunks: dict[int, list[TapChunk]] = field(default_factory=dict, repr=False)
    _table: Tensor | None = field(default=None, repr=False)

    @property
    def volume(self) -> int:
        """Number of kernel taps K^D."""
        return len(self.counts)

    def chunks(self, max_pairs: int) -> list[TapChunk]:
        """The stored pairs as runs of whole taps of at most ``max_pairs`` pairs each (a tap with
        more is a run of its own), each with its taps' slices of the run; cached per bound."""
        if max_pairs not in self._chunks:
            runs: list[TapChunk] = []
            lo = end = 0
            taps: list[tuple[int, int, int]] = []
            for k, c in enumerate(self.counts):
                if c == 0:
                    continue
                if taps and end + c - lo > max_pairs:
                    runs.append(_tap_chunk(self.in_idx[lo:end], self.out_idx[lo:end], taps))
                    lo, taps = end, []
                taps.append((k, end - lo, end - lo + c))
                end += c
            if taps:
                runs.append(_tap_chunk(self.in_idx[lo:end], self.out_idx[lo:end], taps))
            self._chunks[max_pairs] = runs
        return self._chunks[max_pairs]

    def neighbour_table(self) -> Tensor:
        """(n_out, K) input row of every (output, tap), ``n_in`` (a zero row) where absent; cached.

        Well defined because each (output, tap) has at most one input (see the class doc).
        """
        if self._table is None:
            dev = self.in_idx.device
            table = torch.full((self.n_out, self.volume), self.n_in, dtype=torch.int64, device=dev)
            taps = torch.repeat_interleave(
                torch.arange(self.volume, device=dev), torch.tensor(self.counts, device=dev)
            )
            table.view(-1).index_copy_(0, self.out_idx * self.volume + taps, self.in_idx)
            if self.identity is not None:
                table[:, self.identity] = torch.arange(self.n_out, device=dev)
            self._table = table
        return self._table

    @property
    def num_pairs(self) -> int:
        """Pairs over all taps, the identity tap included."""
        return len(self.in_idx) + (self.n_out if self.identity is not None else 0)

    def transposed(self) -> KernelMap:
        """The same taps seen from the other side (for a transposed conv)."""
        return KernelMap(
            self.out_idx, self.in_idx, self.counts, self.n_out, self.n_in, self.identity
        )


def _find_pairs(
    cache: CoordinateCache, in_stride: int, out_stride: int, offsets: Tensor, reach: int
) -> tuple[Tensor, Tensor, list[int]]:
    """All (in_row, out_row) with coord_in = coord_out + offset, grouped by offset, from the
    cached set at ``in_stride`` to the one at ``out_stride``; every offset is within ``reach`` of
    zero on each axis."""
    out_coords = cache.coords[out_stride]
    if len(offsets) == 0 or len(out_coords) == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=out_coords.device)
        return empty, empty, [0] * len(offsets)
    out_lo, out_hi = set_box(cache, out_stride)
    need_lo = [out_lo[0]] + [a - reach for a in out_lo[1:]]
    need_hi = [out_hi[0]] + [a + reach for a in out_hi[1:]]
    index = coord_index(cache, in_stride, need_lo, need_hi)
    out_keys = index.set_keys if out_stride == in_stride else index.keys(out_coords)
    off_keys = index.offset_keys(offsets)
    n_out = len(out_keys)
    step = max(1, _QUERY_CHUNK // n_out)
    ins: list[Tensor] = []
    outs: list[Tensor] = []
    counts: list[Tensor] = []
    for k0 in range(0, len(off_keys), step):
        nk = len(off_keys[k0 : k0 + step])
        rows = index.table.lookup((out_keys[None, :] + off_keys[k0 : k0 + step, None]).reshape(-1))
        hit = rows >= 0
        flat = hit.nonzero().squeeze(1)  # ascending: grouped by offset, outputs ascending
        ins.append(rows.index_select(0, flat).long())
        outs.append(flat.remainder(n_out))
        counts.append(hit.view(nk, n_out).sum(1))
    # One host sync per map build (not per forward): the split sizes live as Python ints.
    if len(ins) == 1:
        return ins[0], outs[0], counts[0].tolist()
    return torch.cat(ins), torch.cat(outs), torch.cat(counts).tolist()


def coords_at(cache: CoordinateCache, stride: int, from_stride: int) -> Tensor:
    """The coordinate set at ``stride``, derived (and cached) by flooring the set at
    ``from_stride``.

    Rows are sorted by (batch, x, y, z) so the order depends only on each cloud's own voxels.
    """
    if stride in cache.coords:
        return cache.coords[stride]
    if from_stride not in cache.coords or stride % from_stride:
        raise DiregInputError(
            f"cannot derive stride {stride} coordinates from stride {from_stride} "
            f"(cached strides: {sorted(cache.coords)})"
        )
    fine = cache.coords[from_stride]
    coarse = fine.clone()
    coarse[:, 1:] = torch.div(fine[:, 1:], stride, rounding_mode="floor") * stride
    # Flooring is monotonic: the coarse box is the floored fine box, no pass over the rows.
    lo, hi = set_box(cache, from_stride)
    box = (
        [lo[0]] + [a // stride * stride for a in lo[1:]],
        [hi[0]] + [a // stride * stride for a in hi[1:]],
    )
    cache.kernel_maps[("box", stride)] = box
    cache.kernel_maps[("derived", stride)] = True
    # Keys in the packer of the coarse set's own index: sorted unique keys are that set's keys.
    packer = padded_packer(cache, stride, *box)
    uniq, inverse = torch.unique(packer.keys(coarse), sorted=True, return_inverse=True)
    out = coarse.new_empty((len(uniq), coarse.shape[1]))
    out[inverse] = coarse  # every row of one group is identical, so any writer wins the same
    cache.coords[stride] = out
    cache.kernel_maps[("index", stride)] = CoordIndex(packer, uniq, check_unique=False)
    return out


def submanifold_map(
    cache: CoordinateCache, stride: int, kernel_size: int, dilation: int = 1
) -> KernelMap:
    """Kernel map of a stride-1 conv on the set at ``stride`` (output set = input set)."""
    key = (stride, kernel_size, dilation, "sub")
    if key not in cache.kernel_maps:
        larger = [
            k
            for k in range(kernel_size + 2, _MAX_KERNEL + 1, 2)
            if (stride, k, dilation, "sub") in cache.kernel_maps
        ]
        if larger:  # conv1's 5^D map holds the blocks' 3^D one: select its taps, no lookups
            big = cache.kernel_maps[(stride, larger[0], dilation, "sub")]
            cache.kernel_maps[key] = _inner_taps(big, larger[0], kernel_size, cache.dim)
        else:
            cache.kernel_maps[key] = _submanifold_pairs(cache, stride, kernel_size, dilation)
    return cache.kernel_maps[key]


# Submanifold maps of kernels up to this size are looked for when a smaller one is asked for.
_MAX_KERNEL = 9


def _submanifold_pairs(
    cache: CoordinateCache, stride: int, kernel_size: int, dilation: int
) -> KernelMap:
    coords = cache.coords[stride]
    offsets = kernel_offsets(kernel_size, coords.shape[1] - 1, coords.device)
    centre = len(offsets) // 2
    step = stride * dilation
    # Offsets are symmetric (offset K-1-j = -offset j) and both sides are one set, so the
    # pairs of -o are those of o swapped: query only the first half of the taps.
    half_in, half_out, counts = _find_pairs(
        cache, stride, stride, offsets[:centre] * step, (kernel_size // 2) * step
    )
    # Flipping the concatenation reverses the offset groups too: group j becomes K-1-j.
    i = torch.cat([half_in, half_out.flip(0)])
    o = torch.cat([half_out, half_in.flip(0)])
    counts = counts + [0] + counts[::-1]
    return KernelMap(i, o, counts, len(coords), len(coords), identity=centre)


def _inner_taps(big: KernelMap, big_size: int, size: int, dim: int) -> KernelMap:
    """The map of the centred ``size``^D kernel inside a submanifold ``big_size``^D map: its taps
    are a subset of the big kernel's, in the same raveled order."""
    r, rb = size // 2, big_size // 2
    inner = [all(abs(c) <= r for c in o) for o in itertools.product(range(-rb, rb + 1), repeat=dim)]
    dev = big.in_idx.device
    keep = torch.tensor(inner, device=dev).repeat_interleave(torch.tensor(big.counts, device=dev))
    counts = [c for c, i in zip(big.counts, inner) if i]
    return KernelMap(
        big.in_idx[keep], big.out_idx[keep], counts, big.n_in, big.n_out, identity=len(counts) // 2
    )


def transposed_submanifold_map(
    cache: CoordinateCache, stride: int, kernel_size: int, dilation: int = 1
) -> KernelMap:
    """A stride-1 transposed conv's map: the submanifold map with its pairs swapped."""
    key = (stride, kernel_size, dilation, "sub_tr")
    if key not in cache.kernel_maps:
        cache.kernel_maps[key] = submanifold_map(cache, stride, kernel_size, dilation).transposed()
    return cache.kernel_maps[key]


def strided_map(
    cache: CoordinateCache, stride: int, kernel_size: int, conv_stride: int, dilation: int = 1
) -> KernelMap:
    """Kernel map of a conv from the set at ``stride`` down to the set at
    ``stride * conv_stride``."""
    key = (stride, kernel_size, dilation, "down", conv_stride)
    if key not in cache.kernel_maps:
        fine = cache.coords[stride]
        coarse = coords_at(cache, stride * conv_stride, stride)
        step = stride * dilation
        offsets = kernel_offsets(kernel_size, fine.shape[1] - 1, fine.device) * step
        i, o, counts = _find_pairs(
            cache, stride, stride * conv_stride, offsets, (kernel_size // 2) * step
        )
        cache.kernel_maps[key] = KernelMap(i, o, counts, len(fine), len(coarse))
    return cache.kernel_maps[key]


def transposed_map(
    cache: CoordinateCache, stride: int, kernel_size: int, conv_stride: int, dilation: int = 1
) -> KernelMap:
    """Kernel map of a transposed conv from ``stride`` up onto the cached set at
    ``stride / conv_stride``."""
    if stride % conv_stride or (stride // conv_stride) not in cache.coords:
        raise DiregInputError(
            f"transposed conv from stride {stride} needs the stride "
            f"{stride // conv_stride} coordinates of the encoder in the cache "
            f"(cached strides: {sorted(cache.coords)})"
        )
    key = (stride, kernel_size, dilation, "up", conv_stride)
    if key not in cache.kernel_maps:
        down = strided_map(cache, stride // conv_stride, kernel_size, conv_stride, dilation)
        cache.kernel_maps[key] = down.transposed()
    return cache.kernel_maps[key]
