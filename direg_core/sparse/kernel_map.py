"""Coordinate sets per stride and kernel maps, by hashing integer voxel coordinates.

A kernel map lists, for each kernel offset ``k``, the pairs (in_row, out_row) with
``coord_in = coord_out + offset_k * step``: the rows that one dense-conv tap connects. Coordinates
(batch included) are packed into one integer key, linear in the coordinates, so every
(output, offset) query is ``key(out) + key(offset)``, looked up in a dense cell table when the
cloud's box is small and in a vectorised open-addressing hash table otherwise: whole-array torch
ops only, no Python dicts, and it runs on any device. The lookup structure of each coordinate set
is cached beside the maps, so the maps of one stride share it.

Semantics follow MinkowskiEngine (hypercube kernels, cross-correlation like ``torch.conv*d``):
- submanifold (stride 1): output set = input set, ``step = tensor_stride * dilation``;
- strided (stride t): output set = ``unique(floor(c / (s t)) * s t)``, taps at
  ``offset * s * dilation`` around each output (equals a dense conv with stride t, padding k // 2,
  at the occupied sites);
- transposed: the strided map from the finer cached set, with in and out swapped.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from torch import Tensor

from direg_core.errors import DiregInputError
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


class _Packer:
    """Packs (batch, x, ...) rows within [lo, hi] into int64 keys ``sum((c - lo) / unit * mult)``.

    ``unit`` is the tensor stride: every coordinate (and offset) at stride s is a multiple of s,
    so packing in units of s keeps coarse boxes s^D times smaller. Linear, so
    key(c + o) = key(c) + key_offset(o) for any c + o still inside the bounds. The bounds are
    Python ints (multiples of ``unit`` on the spatial axes): building a packer syncs nothing.
    """

    def __init__(self, lo: list[int], hi: list[int], unit: int, device: torch.device) -> None:
        self.unit = unit
        scale = [1] + [unit] * (len(lo) - 1)
        ext = [(h - a) // u + 1 for a, h, u in zip(lo, hi, scale)]
        total = math.prod(ext)
        if total >= 2**62:
            raise DiregInputError(
                f"voxel coordinate range {ext} is too large to hash into int64; "
                "use a larger voxel size or crop the cloud"
            )
        mult = [math.prod(ext[d + 1 :]) for d in range(len(ext))]
        self.lo, self.hi, self.cells = lo, hi, total
        # key = sum(c // scale * mult) - base, exact because lo is a multiple of the scale.
        self.base = sum(a // u * m for a, u, m in zip(lo, scale, mult))
        self.mult = torch.tensor(mult, dtype=torch.int64, device=device)
        self.scale = torch.tensor(scale, dtype=torch.int64, device=device)

    def covers(self, lo: list[int], hi: list[int]) -> bool:
        return all(a >= b for a, b in zip(lo, self.lo)) and all(a <= b for a, b in zip(hi, self.hi))

    def keys(self, coords: Tensor) -> Tensor:
        if self.unit != 1:
            coords = coords // self.scale
        return (coords * self.mult).sum(1) - self.base

    def offset_keys(self, offsets: Tensor) -> Tensor:
        return (offsets // self.unit * self.mult[1:]).sum(1)


def _duplicate_error() -> DiregInputError:
    return DiregInputError(
        "sparse tensor has duplicate coordinates (the same voxel twice in one "
        "cloud); voxelise before batching"
    )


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


class _KeyTable:
    """Open-addressing (linear probing) hash table from int64 keys >= 0 to row indices.

    Built and queried with whole-array torch ops, one probe step per round, so it runs on any
    device. ``torch.searchsorted`` was ~70 ns per query on the target CPU (75 ms for one 3^3 map
    of 20k voxels); a hash probe round is a gather and a compare, ~10x cheaper.
    """

    _GOLDEN = -7046029254386353131  # 0x9E3779B97F4A7C15 as int64: Fibonacci hashing multiplier

    def __init__(self, keys: Tensor) -> None:
        n = len(keys)
        # Load factor <= 1/4 keeps misses (most queries of a sparse kernel) at ~1 probe.
        self.bits = max(4, int(math.ceil(math.log2(max(1, 4 * n)))))
        size = 1 << self.bits
        self.mask = size - 1
        self.slot_keys = torch.full((size,), -1, dtype=torch.int64, device=keys.device)
        self.slot_rows = torch.full((size,), -1, dtype=torch.int64, device=keys.device)
        rows = torch.arange(n, device=keys.device)
        slot = self._hash(keys)
        self.max_probe = 0
        while len(rows):
            occupant = self.slot_keys[slot]
            if bool((occupant == keys[rows]).any()):
                raise _duplicate_error()
            empty = occupant == -1
            c_slot, c_row = slot[empty], rows[empty]
            self.slot_rows[c_slot] = c_row  # rows racing for one slot: exactly one write survives
            won = self.slot_rows[c_slot] == c_row
            self.slot_keys[c_slot[won]] = keys[c_row[won]]
            if bool((self.slot_keys[c_slot[~won]] == keys[c_row[~won]]).any()):
                raise _duplicate_error()
            retry = ~empty  # slot taken before this round, or by a rival in this round
            retry[empty.nonzero(as_tuple=True)[0][~won]] = True
            rows, slot = rows[retry], (slot[retry] + 1) & self.mask
            self.max_probe += 1

    def _hash(self, keys: Tensor) -> Tensor:
        # int64 multiplication wraps on every torch backend; the top bits are the well-mixed ones.
        return ((keys * self._GOLDEN) >> (64 - self.bits)) & self.mask

    def lookup(self, queries: Tensor) -> Tensor:
        """Row of each query key, -1 where absent."""
        # Round 0 over all queries without compaction (index_select is ~5x faster than boolean
        # or advanced indexing on CPU); only the few queries that hit a foreign key probe on.
        slot = self._hash(queries)
        occupant = self.slot_keys.index_select(0, slot)
        hit = occupant == queries
        found = torch.where(hit, self.slot_rows.index_select(0, slot), -1)
        active = ((~hit) & (occupant != -1)).nonzero().squeeze(1)
        slot = slot.index_select(0, active)
        q = queries.index_select(0, active)
        for _ in range(1, self.max_probe):
            if len(active) == 0:
                break
            slot = (slot + 1) & self.mask
            occupant = self.slot_keys.index_select(0, slot)
            hit = occupant == q
            found.index_copy_(0, active[hit], self.slot_rows.index_select(0, slot[hit]))
            go_on = (~hit) & (occupant != -1)
            active, slot, q = active[go_on], slot[go_on], q[go_on]
        return found


class _DenseTable:
    """Row of every cell of the packed box (int32, -1 empty): one gather per query.

    Used when the box is small next to the cloud (radar scans, 3DMatch fragments): no probing.
    """

    def __init__(self, keys: Tensor, cells: int, check_unique: bool = True) -> None:
        """``keys`` int64 (``index_copy_`` wants int64 indices)."""
        self.rows = torch.full((cells,), -1, dtype=torch.int32, device=keys.device)
        order = torch.arange(len(keys), dtype=torch.int32, device=keys.device)
        self.rows.index_copy_(0, keys, order)
        if check_unique and len(keys) and bool((self.rows.index_select(0, keys) != order).any()):
            raise _duplicate_error()  # two rows wrote one cell

    def lookup(self, queries: Tensor) -> Tensor:
        return self.rows.index_select(0, queries)


# Dense tables while the box has at most this many cells (32 MB of int32) and at most this many
# cells per voxel; beyond, the fill costs more than hashing (~30 ns per query on the 2-core CPU).
_DENSE_MAX_CELLS = 1 << 23
_DENSE_MAX_CELLS_PER_ROW = 512


class _CoordIndex:
    """Key lookup for one coordinate set, within a box padded for the kernels' reach.

    ``set_keys`` are the set's own keys in row order (the outputs of its submanifold maps).
    """

    def __init__(self, packer: _Packer, set_keys: Tensor, check_unique: bool) -> None:
        self.packer = packer
        cells = packer.cells
        # Dense keys fit int32: half the memory traffic of every query pass.
        self.dense = cells <= _DENSE_MAX_CELLS and cells <= _DENSE_MAX_CELLS_PER_ROW * max(
            1, len(set_keys)
        )
        self.set_keys = set_keys.int() if self.dense else set_keys
        if self.dense:
            self.table: _DenseTable | _KeyTable = _DenseTable(set_keys, cells, check_unique)
        else:
            self.table = _KeyTable(set_keys)

    def keys(self, coords: Tensor) -> Tensor:
        keys = self.packer.keys(coords)
        return keys.int() if self.dense else keys

    def offset_keys(self, offsets: Tensor) -> Tensor:
        keys = self.packer.offset_keys(offsets)
        return keys.int() if self.dense else keys


def _box(cache: CoordinateCache, stride: int) -> tuple[list[int], list[int]]:
    """(lo, hi) of the set at ``stride`` per column, batch included, as Python ints; cached (one
    host sync for a set given by the caller, none for a set derived by ``coords_at``)."""
    key = ("box", stride)
    if key not in cache.kernel_maps:
        coords = cache.coords[stride]
        lo, hi = torch.aminmax(coords, dim=0)
        bounds = torch.cat([lo, hi]).tolist()
        cache.kernel_maps[key] = (bounds[: coords.shape[1]], bounds[coords.shape[1] :])
    box: tuple[list[int], list[int]] = cache.kernel_maps[key]
    return box


def _padded_packer(
    cache: CoordinateCache, stride: int, need_lo: list[int], need_hi: list[int]
) -> _Packer:
    """A packer for the set at ``stride`` whose box also covers [need_lo, need_hi], with a slack
    of a few strides on each side so that the next maps at this stride fit too."""
    lo, hi = _box(cache, stride)
    slack = [0] + [4 * stride] * (len(lo) - 1)
    lo = [min(a, b) - s for a, b, s in zip(lo, need_lo, slack)]
    hi = [max(a, b) + s for a, b, s in zip(hi, need_hi, slack)]
    return _Packer(lo, hi, stride, next(iter(cache.coords.values())).device)


def _coord_index(
    cache: CoordinateCache, stride: int, need_lo: list[int], need_hi: list[int]
) -> _CoordIndex:
    """The cached index of the set at ``stride`` whose box covers [need_lo, need_hi] (rebuilt,
    larger, if an earlier one does not: several maps at one stride share one table)."""
    key = ("index", stride)
    index = cache.kernel_maps.get(key)
    if index is None or not index.packer.covers(need_lo, need_hi):
        packer = _padded_packer(cache, stride, need_lo, need_hi)
        # A set that coords_at derived is unique by construction; the caller's is checked.
        derived = ("derived", stride) in cache.kernel_maps
        index = _CoordIndex(packer, packer.keys(cache.coords[stride]), not derived)
        cache.kernel_maps[key] = index
    return index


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
    out_lo, out_hi = _box(cache, out_stride)
    need_lo = [out_lo[0]] + [a - reach for a in out_lo[1:]]
    need_hi = [out_hi[0]] + [a + reach for a in out_hi[1:]]
    index = _coord_index(cache, in_stride, need_lo, need_hi)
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
    lo, hi = _box(cache, from_stride)
    box = (
        [lo[0]] + [a // stride * stride for a in lo[1:]],
        [hi[0]] + [a // stride * stride for a in hi[1:]],
    )
    cache.kernel_maps[("box", stride)] = box
    cache.kernel_maps[("derived", stride)] = True
    # Keys in the packer of the coarse set's own index: sorted unique keys are that set's keys.
    packer = _padded_packer(cache, stride, *box)
    uniq, inverse = torch.unique(packer.keys(coarse), sorted=True, return_inverse=True)
    out = coarse.new_empty((len(uniq), coarse.shape[1]))
    out[inverse] = coarse  # every row of one group is identical, so any writer wins the same
    cache.coords[stride] = out
    cache.kernel_maps[("index", stride)] = _CoordIndex(packer, uniq, check_unique=False)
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
