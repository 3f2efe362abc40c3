"""The lookup structure of one coordinate set: integer voxel coordinates packed into one key
each, found by a dense cell table when the set's box is small and by a vectorised
open-addressing hash table otherwise (whole-array torch ops, any device). ``kernel_map.py``
builds its maps on these; each set's index is cached in its ``CoordinateCache``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from direg_core.errors import DiregInputError
from direg_core.sparse.tensor import CoordinateCache


class Packer:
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


def duplicate_error() -> DiregInputError:
    return DiregInputError(
        "sparse tensor has duplicate coordinates (the same voxel twice in one "
        "cloud); voxelise before batching"
    )


class KeyTable:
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
                raise duplicate_error()
            empty = occupant == -1
            c_slot, c_row = slot[empty], rows[empty]
            self.slot_rows[c_slot] = c_row  # rows racing for one slot: exactly one write survives
            won = self.slot_rows[c_slot] == c_row
            self.slot_keys[c_slot[won]] = keys[c_row[won]]
            if bool((self.slot_keys[c_slot[~won]] == keys[c_row[~won]]).any()):
                raise duplicate_error()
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


class DenseTable:
    """Row of every cell of the packed box (int32, -1 empty): one gather per query.

    Used when the box is small next to the cloud (radar scans, 3DMatch fragments): no probing.
    """

    def __init__(self, keys: Tensor, cells: int, check_unique: bool = True) -> None:
        """``keys`` int64 (``index_copy_`` wants int64 indices)."""
        self.rows = torch.full((cells,), -1, dtype=torch.int32, device=keys.device)
        order = torch.arange(len(keys), dtype=torch.int32, device=keys.device)
        self.rows.index_copy_(0, keys, order)
        if check_unique and len(keys) and bool((self.rows.index_select(0, keys) != order).any()):
            raise duplicate_error()  # two rows wrote one cell

    def lookup(self, queries: Tensor) -> Tensor:
        return self.rows.index_select(0, queries)


# Dense tables while the box has at most this many cells (32 MB of int32) and at most this many
# cells per voxel; beyond, the fill costs more than hashing (~30 ns per query on the 2-core CPU).
DENSE_MAX_CELLS = 1 << 23
DENSE_MAX_CELLS_PER_ROW = 512


class CoordIndex:
    """Key lookup for one coordinate set, within a box padded for the kernels' reach.

    ``set_keys`` are the set's own keys in row order (the outputs of its submanifold maps).
    """

    def __init__(self, packer: Packer, set_keys: Tensor, check_unique: bool) -> None:
        self.packer = packer
        cells = packer.cells
        # Dense keys fit int32: half the memory traffic of every query pass.
        self.dense = cells <= DENSE_MAX_CELLS and cells <= DENSE_MAX_CELLS_PER_ROW * max(
            1, len(set_keys)
        )
        self.set_keys = set_keys.int() if self.dense else set_keys
        if self.dense:
            self.table: DenseTable | KeyTable = DenseTable(set_keys, cells, check_unique)
        else:
            self.table = KeyTable(set_keys)

    def keys(self, coords: Tensor) -> Tensor:
        keys = self.packer.keys(coords)
        return keys.int() if self.dense else keys

    def offset_keys(self, offsets: Tensor) -> Tensor:
        keys = self.packer.offset_keys(offsets)
        return keys.int() if self.dense else keys


def set_box(cache: CoordinateCache, stride: int) -> tuple[list[int], list[int]]:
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


def padded_packer(
    cache: CoordinateCache, stride: int, need_lo: list[int], need_hi: list[int]
) -> Packer:
    """A packer for the set at ``stride`` whose box also covers [need_lo, need_hi], with a slack
    of a few strides on each side so that the next maps at this stride fit too."""
    lo, hi = set_box(cache, stride)
    slack = [0] + [4 * stride] * (len(lo) - 1)
    lo = [min(a, b) - s for a, b, s in zip(lo, need_lo, slack)]
    hi = [max(a, b) + s for a, b, s in zip(hi, need_hi, slack)]
    return Packer(lo, hi, stride, next(iter(cache.coords.values())).device)


def coord_index(
    cache: CoordinateCache, stride: int, need_lo: list[int], need_hi: list[int]
) -> CoordIndex:
    """The cached index of the set at ``stride`` whose box covers [need_lo, need_hi] (rebuilt,
    larger, if an earlier one does not: several maps at one stride share one table)."""
    key = ("index", stride)
    index = cache.kernel_maps.get(key)
    if index is None or not index.packer.covers(need_lo, need_hi):
        packer = padded_packer(cache, stride, need_lo, need_hi)
        # A set that coords_at derived is unique by construction; the caller's is checked.
        derived = ("derived", stride) in cache.kernel_maps
        index = CoordIndex(packer, packer.keys(cache.coords[stride]), not derived)
        cache.kernel_maps[key] = index
    return index
