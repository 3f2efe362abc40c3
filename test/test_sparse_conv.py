"""Sparse conv == torch dense conv (outputs and gradients) on small occupied grids, D = 2 and 3."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from direg_core.errors import DiregInputError
from direg_core.sparse import SparseConv, SparseTensor, batch_voxels, kernel_offsets, split_rows
from direg_core.sparse import conv as conv_module
from direg_core.sparse import coord_index as ci
from direg_core.sparse import kernel_map as km
from direg_core.sparse.coord_index import KeyTable
from direg_core.sparse.kernel_map import coords_at
from direg_core.voxelize import Voxels

TOL = dict(rtol=1e-5, atol=1e-5)
SHIFT = (
    -8
)  # a multiple of every stride used: negative coords exercise floor division, cells stay put
DENSE = {2: (F.conv2d, F.conv_transpose2d), 3: (F.conv3d, F.conv_transpose3d)}


def _grid(dim: int, n: int, batch: int, p: float, seed: int) -> torch.Tensor:
    """(batch, n, ..., n) boolean occupancy."""
    g = torch.Generator().manual_seed(seed)
    return torch.rand((batch,) + (n,) * dim, generator=g) < p


def _sparse_from_mask(mask: torch.Tensor, dense: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Coords [b, x + SHIFT, ...] and (M, C) feats of a dense (B, C, n...) tensor at ``mask``."""
    idx = mask.nonzero()
    feats = dense.movedim(1, -1)[mask]
    coords = idx.clone()
    coords[:, 1:] += SHIFT
    return coords, feats


def _dense_at(dense: torch.Tensor, coords: torch.Tensor, stride: int) -> torch.Tensor:
    """Rows of a dense (B, C, n...) tensor at sparse coords of tensor stride ``stride``."""
    b = coords[:, 0]
    sp = (coords[:, 1:] - SHIFT) // stride
    return dense.movedim(1, -1)[(b, *sp.T)]


def _sparse_weight(w_dense: torch.Tensor, transposed: bool) -> torch.Tensor:
    """Dense (Cout, Cin, k...) [conv] / (Cin, Cout, k...) [transposed] -> (K, Cin, Cout)."""
    d = w_dense.ndim - 2
    cin_axis, cout_axis = (0, 1) if transposed else (1, 0)
    perm = tuple(range(2, 2 + d)) + (cin_axis, cout_axis)
    return w_dense.permute(perm).reshape(-1, w_dense.shape[cin_axis], w_dense.shape[cout_axis])


def _conv(cin: int, cout: int, k: int, dim: int, w_dense: torch.Tensor, **kw) -> SparseConv:
    conv = SparseConv(cin, cout, k, dim=dim, **kw).double()
    with torch.no_grad():
        conv.weight.copy_(_sparse_weight(w_dense, kw.get("transposed", False)))
    return conv


@pytest.fixture(params=["gather", "gather in runs of at most 5 pairs", "im2col"])
def method(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """The conv kernel under test. The gather path applies taps in runs of whole taps (one gather
    and one scatter each); a bound of 5 pairs splits every map into many runs and leaves taps of
    more than 5 pairs alone in theirs."""
    if request.param.startswith("gather in runs"):
        monkeypatch.setattr(conv_module, "_RUN_PAIRS", 5)
        return "gather"
    return request.param


@pytest.mark.parametrize(
    "dim,n,k,dilation", [(2, 12, 3, 1), (2, 12, 5, 1), (2, 12, 3, 2), (3, 8, 3, 1), (3, 8, 5, 1)]
)
def test_submanifold_matches_dense(dim, n, k, dilation, method):
    torch.manual_seed(0)
    cin, cout = 3, 4
    mask = _grid(dim, n, 2, 0.35, seed=dim + k)
    dense = torch.randn(2, cin, *(n,) * dim, dtype=torch.float64) * mask[:, None]
    dense.requires_grad_(True)
    w_d = torch.randn(cout, cin, *(k,) * dim, dtype=torch.float64, requires_grad=True)
    coords, feats = _sparse_from_mask(mask, dense.detach())
    feats.requires_grad_(True)
    conv = _conv(cin, cout, k, dim, w_d.detach(), dilation=dilation, method=method)
    out = conv(SparseTensor(coords, feats))
    assert out.stride == 1 and torch.equal(out.coords, coords)
    # Dense conv on the masked grid, read at the occupied sites.
    ref = DENSE[dim][0](dense, w_d, padding=(k // 2) * dilation, dilation=dilation)
    out_d = _dense_at(ref, coords, 1)
    torch.testing.assert_close(out.feats, out_d, **TOL)
    r = torch.randn_like(out_d)
    (out.feats * r).sum().backward()
    (out_d * r).sum().backward()
    torch.testing.assert_close(feats.grad, _dense_at(dense.grad, coords, 1), **TOL)
    torch.testing.assert_close(conv.weight.grad, _sparse_weight(w_d.grad, False), **TOL)


@pytest.mark.parametrize("dim,n", [(2, 16), (3, 8)])
def test_strided_chain_matches_dense(dim, n, method):
    """Two stride-2 convs then a submanifold conv at stride 4 (taps scale with tensor stride)."""
    torch.manual_seed(1)
    conv_d = DENSE[dim][0]
    cin, c1, c2 = 2, 3, 4
    mask = _grid(dim, n, 2, 0.3, seed=10 + dim)
    dense = (torch.randn(2, cin, *(n,) * dim, dtype=torch.float64) * mask[:, None]).requires_grad_()
    w1 = torch.randn(c1, cin, *(3,) * dim, dtype=torch.float64, requires_grad=True)
    w2 = torch.randn(c2, c1, *(3,) * dim, dtype=torch.float64, requires_grad=True)
    w3 = torch.randn(c2, c2, *(3,) * dim, dtype=torch.float64, requires_grad=True)

    coords, feats = _sparse_from_mask(mask, dense.detach())
    feats.requires_grad_(True)
    x = SparseTensor(coords, feats)
    convs = [
        _conv(cin, c1, 3, dim, w1.detach(), stride=2, method=method),
        _conv(c1, c2, 3, dim, w2.detach(), stride=2, method=method),
        _conv(c2, c2, 3, dim, w3.detach(), method=method),
    ]
    s2 = convs[0](x)
    s4 = convs[1](s2)
    s4b = convs[2](s4)
    assert (s2.stride, s4.stride, s4b.stride) == (2, 4, 4)
    assert bool((s2.coords[:, 1:] % 2 == 0).all()) and bool((s4.coords[:, 1:] % 4 == 0).all())

    # Dense reference: each sparse level exists only at its occupied cells, so mask between convs.
    def occ(c: torch.Tensor, stride: int, size: int) -> torch.Tensor:
        m = torch.zeros((2,) + (size,) * dim, dtype=torch.bool)
        m[(c[:, 0], *((c[:, 1:] - SHIFT) // stride).T)] = True
        return m[:, None]

    d2 = conv_d(dense, w1, stride=2, padding=1) * occ(s2.coords, 2, n // 2)
    d4 = conv_d(d2, w2, stride=2, padding=1) * occ(s4.coords, 4, n // 4)
    d4b = conv_d(d4, w3, padding=1)
    # The coarse sets are exactly the cells holding a finer voxel.
    assert torch.equal(
        occ(s2.coords, 2, n // 2)[:, 0],
        F.max_pool2d(mask.double(), 2).bool()
        if dim == 2
        else F.max_pool3d(mask.double(), 2).bool(),
    )
    for got, ref, st in [(s2, d2, 2), (s4, d4, 4), (s4b, d4b, 4)]:
        torch.testing.assert_close(got.feats, _dense_at(ref, got.coords, st), **TOL)
    r = torch.randn_like(s4b.feats)
    (s4b.feats * r).sum().backward()
    (_dense_at(d4b, s4b.coords, 4) * r).sum().backward()
    torch.testing.assert_close(feats.grad, _dense_at(dense.grad, coords, 1), **TOL)
    for conv, w in zip(convs, [w1, w2, w3]):
        torch.testing.assert_close(conv.weight.grad, _sparse_weight(w.grad, False), **TOL)


@pytest.mark.parametrize("dim,n,stride", [(2, 12, 2), (3, 8, 2), (2, 12, 1)])
def test_transposed_matches_dense(dim, n, stride, method):
    """Transposed conv from the coarse set back onto the cached fine set."""
    torch.manual_seed(2)
    convt_d = DENSE[dim][1]
    cin, cout = 3, 2
    mask = _grid(dim, n, 2, 0.3, seed=20 + dim)
    fine = torch.cat([mask.nonzero()[:, :1], mask.nonzero()[:, 1:] + SHIFT], 1)
    x = SparseTensor(fine, torch.zeros(len(fine), 1, dtype=torch.float64))
    coarse = coords_at(x.cache, stride, 1)
    feats = torch.randn(len(coarse), cin, dtype=torch.float64, requires_grad=True)
    xc = SparseTensor(coarse, feats, stride, x.cache)
    w_d = torch.randn(cin, cout, *(3,) * dim, dtype=torch.float64, requires_grad=True)
    conv = _conv(cin, cout, 3, dim, w_d.detach(), stride=stride, transposed=True, method=method)
    out = conv(xc)
    assert out.stride == 1 and out.coords is fine  # the encoder's rows, in the encoder's order

    m = n // stride
    dense = torch.zeros((2, cin) + (m,) * dim, dtype=torch.float64)
    dense.movedim(1, -1)[(coarse[:, 0], *((coarse[:, 1:] - SHIFT) // stride).T)] = feats.detach()
    dense.requires_grad_(True)
    ref = convt_d(dense, w_d, stride=stride, padding=1, output_padding=stride - 1)
    out_d = _dense_at(ref, fine, 1)
    torch.testing.assert_close(out.feats, out_d, **TOL)
    r = torch.randn_like(out_d)
    (out.feats * r).sum().backward()
    (out_d * r).sum().backward()
    torch.testing.assert_close(feats.grad, _dense_at(dense.grad, coarse, stride), **TOL)
    torch.testing.assert_close(conv.weight.grad, _sparse_weight(w_d.grad, True), **TOL)


@pytest.mark.parametrize("dim", [2, 3])
def test_batches_do_not_leak(dim):
    """Clouds overlapping in space stay independent: batched result == each cloud alone."""
    rng = np.random.default_rng(3)
    clouds = []
    for _ in range(3):
        c = np.unique(rng.integers(-5, 5, (60, dim)), axis=0)
        clouds.append(
            Voxels(
                coords=c,
                points=c.astype(float),
                kept=np.arange(len(c)),
                features=rng.normal(size=(len(c), 2)).astype(np.float32),
                point_to_voxel=np.arange(len(c)),
                voxel_size=1.0,
            )
        )
    torch.manual_seed(0)
    convs = [
        SparseConv(2, 4, 3, dim=dim),
        SparseConv(4, 4, 3, stride=2, dim=dim),
        SparseConv(4, 3, 3, stride=2, dim=dim, transposed=True),
    ]

    def run(vs):
        x = batch_voxels(vs)
        return split_rows(convs[2](convs[1](convs[0](x))).feats, x.cache.batch_sizes)

    batched = run(clouds)
    for b, v in enumerate(clouds):
        torch.testing.assert_close(batched[b], run([v])[0], rtol=1e-5, atol=1e-6)


def test_batch_voxels_layout():
    rng = np.random.default_rng(4)
    vs = [
        Voxels(
            coords=c,
            points=c.astype(float),
            features=np.ones((len(c), 1), np.float32),
            kept=np.arange(len(c)),
            point_to_voxel=np.arange(len(c)),
            voxel_size=0.5,
        )
        for c in (rng.integers(0, 9, (5, 2)), rng.integers(0, 9, (3, 2)))
    ]
    x = batch_voxels(vs)
    assert x.coords.dtype == torch.int64 and x.coords.shape == (8, 3)
    assert x.coords[:, 0].tolist() == [0] * 5 + [1] * 3
    assert torch.equal(x.coords[5:, 1:], torch.as_tensor(vs[1].coords))
    assert x.cache.batch_sizes == (5, 3) and x.feats.dtype == torch.float32
    assert [len(p) for p in split_rows(x.feats, x.cache.batch_sizes)] == [5, 3]
    with pytest.raises(DiregInputError):
        batch_voxels([])


def test_kernel_offsets_follow_dense_order():
    offs = kernel_offsets(3, 2)
    assert offs.tolist()[:4] == [[-1, -1], [-1, 0], [-1, 1], [0, -1]] and len(offs) == 9
    assert kernel_offsets(5, 3).shape == (125, 3)
    with pytest.raises(DiregInputError):
        kernel_offsets(2, 3)


def test_duplicate_coordinates_raise():
    coords = torch.tensor([[0, 1, 1], [0, 1, 1], [0, 2, 1]])
    x = SparseTensor(coords, torch.ones(3, 1))
    with pytest.raises(DiregInputError, match="duplicate"):
        SparseConv(1, 1, 3, dim=2)(x)


def test_hash_table_many_collisions():
    """Keys on a lattice (what packed coordinates are) all round-trip; absent keys miss."""
    keys = torch.arange(0, 5000 * 64, 64)
    table = KeyTable(keys)
    assert torch.equal(table.lookup(keys), torch.arange(5000))
    assert bool((table.lookup(keys + 1) == -1).all())


@pytest.mark.parametrize("dim", [2, 3])
def test_hash_and_dense_indexes_give_the_same_maps(dim, monkeypatch):
    """Large boxes switch from the dense cell table to the hash table; the maps must not change."""
    rng = np.random.default_rng(5)
    c = np.unique(rng.integers(-30, 30, (800, dim)), axis=0)
    coords = torch.cat([torch.zeros(len(c), 1, dtype=torch.int64), torch.as_tensor(c)], 1)
    coords = torch.cat([coords, coords + torch.tensor([1] + [3] * dim)])  # a second cloud

    def maps() -> list:
        x = SparseTensor(coords, torch.zeros(len(coords), 1))
        out = [
            km.submanifold_map(x.cache, 1, 5),
            km.strided_map(x.cache, 1, 3, 2),
            km.submanifold_map(x.cache, 2, 3),
            km.strided_map(x.cache, 2, 3, 2),
        ]
        kinds = {type(v.table).__name__ for k, v in x.cache.kernel_maps.items() if k[0] == "index"}
        return [(m.counts, m.in_idx, m.out_idx) for m in out], kinds

    dense, kinds_d = maps()
    monkeypatch.setattr(ci, "DENSE_MAX_CELLS", 0)
    hashed, kinds_h = maps()
    assert "DenseTable" in kinds_d and kinds_h == {"KeyTable"}
    for (cd, i_d, o_d), (ch, i_h, o_h) in zip(dense, hashed):
        assert cd == ch and torch.equal(i_d, i_h) and torch.equal(o_d, o_h)


def test_int64_multiplication_wraps():
    """The hash relies on two's-complement wrap of int64 products."""
    a = torch.tensor([2**62], dtype=torch.int64)
    assert int(a * 4) == 0


def test_transposed_needs_cached_fine_set():
    x = SparseTensor(torch.tensor([[0, 0, 0], [0, 4, 4]]), torch.ones(2, 1), stride=4)
    with pytest.raises(DiregInputError, match="stride 2"):
        SparseConv(1, 1, 3, stride=2, dim=2, transposed=True)(x)


def test_runs_of_whole_taps_cover_every_pair_once() -> None:
    """KernelMap.chunks: consecutive runs of whole taps, none over the bound unless one tap is."""
    counts = [3, 0, 7, 2, 2, 0, 4]
    n = sum(counts)
    kmap = km.KernelMap(torch.arange(n), torch.arange(n) + 100, counts, n, n + 100)
    runs = kmap.chunks(5)
    assert [[k for k, _, _ in r.taps] for r in runs] == [[0], [2], [3, 4], [6]]
    assert torch.equal(torch.cat([r.in_idx for r in runs]), kmap.in_idx)
    assert torch.equal(torch.cat([r.out_idx for r in runs]), kmap.out_idx)
    for r in runs:
        assert [b - a for _, a, b in r.taps] == [counts[k] for k, _, _ in r.taps]
        assert r.taps[0][1] == 0 and r.taps[-1][2] == len(r.in_idx)
    assert kmap.chunks(5) is runs  # cached
    assert len(kmap.chunks(100)) == 1


@pytest.mark.parametrize("dim", [2, 3])
def test_smaller_kernel_map_from_a_larger_one_equals_its_own(dim: int) -> None:
    """A 3^D submanifold map taken from the cached 5^D one (conv1's, then the blocks') holds the
    same pairs in the same order as one looked up on its own; so does a derived coarse set's."""
    rng = np.random.default_rng(7)
    c = np.unique(rng.integers(-20, 20, (600, dim)), axis=0)
    coords = torch.cat([torch.zeros(len(c), 1, dtype=torch.int64), torch.as_tensor(c)], 1)

    def maps(big_first: bool) -> list[km.KernelMap]:
        cache = SparseTensor(coords, torch.zeros(len(coords), 1)).cache
        if big_first:
            km.submanifold_map(cache, 1, 5)
        km.strided_map(cache, 1, 3, 2)
        if big_first:
            km.submanifold_map(cache, 2, 5)
        return [km.submanifold_map(cache, 1, 3), km.submanifold_map(cache, 2, 3)]

    for derived, own in zip(maps(True), maps(False)):
        assert derived.counts == own.counts and derived.identity == own.identity
        assert torch.equal(derived.in_idx, own.in_idx) and torch.equal(derived.out_idx, own.out_idx)


@pytest.mark.parametrize("dim", [2, 3])
def test_inference_path_equals_the_autograd_path(dim: int, method: str) -> None:
    """Without grad a conv skips its autograd node and adds the bias inside its first GEMM: the
    same outputs as with grad, for submanifold, strided, transposed and 1x1 convs, with a bias
    and with a folded (weight, bias) passed in."""
    torch.manual_seed(3)
    n = 12 if dim == 2 else 8
    mask = _grid(dim, n, 2, 0.35, seed=30 + dim)
    coords = torch.cat([mask.nonzero()[:, :1], mask.nonzero()[:, 1:] + SHIFT], 1)
    x = SparseTensor(coords, torch.randn(len(coords), 6, dtype=torch.float64))
    convs = [
        SparseConv(6, 5, 3, dim=dim, bias=True, method=method),
        SparseConv(5, 4, 3, stride=2, dim=dim, bias=True, method=method),
        SparseConv(4, 3, 3, stride=2, dim=dim, transposed=True, bias=True, method=method),
        SparseConv(3, 2, 1, dim=dim, bias=True, method=method),
    ]
    convs = [c.double() for c in convs]

    def chain(folded: bool) -> list[torch.Tensor]:
        out, feats = x, []
        for c in convs:
            params = (c.weight * 0.5, c.bias + 1.0) if folded else None
            out = c(out, params)
            feats.append(out.feats)
        return feats

    for folded in (False, True):
        with torch.enable_grad():
            ref = chain(folded)
        assert all(r.requires_grad for r in ref)  # the weights are parameters: autograd ran
        with torch.inference_mode():
            got = chain(folded)
        for g, r in zip(got, ref):
            torch.testing.assert_close(g, r.detach(), rtol=1e-12, atol=1e-12)
