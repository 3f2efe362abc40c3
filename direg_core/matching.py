"""Putative correspondences: nearest neighbours in feature space, source -> target.

DiReg (like FCGF) matches every source voxel to its nearest target feature, without a mutual
check: RANSAC handles the outliers and the trainer wants a match for every source point.
``k > 1`` hands RANSAC the k nearest target features of each source voxel (``matching.top_k``):
on radar, where a voxel's nearest feature is right for ~6 % of voxels, the true partner is far
more often among the first few, and the inlier count of the true pose grows faster than that of
a wrong one (measured: docs/DEPARTURES.md). The metrics (IR, FMR) use the nearest only.
Backends: faiss ``IndexFlatL2`` (exact) on CPU, the fastest there; torch (chunked matmul + argmin)
for CUDA tensors or when faiss is not installed (``python -m bench.perf.solvers`` compares them).
"""

from __future__ import annotations

from types import ModuleType
from typing import Literal

import numpy as np
import torch

from direg_core.errors import DiregInputError

faiss: ModuleType | None
try:  # faiss-cpu is optional: torch covers everything, only slower on CPU
    import faiss
except ImportError:  # pragma: no cover - exercised only where faiss is absent
    faiss = None

Backend = Literal["auto", "faiss", "torch"]
# Distance-matrix elements per torch chunk (float32: 64 MB), to bound memory on 20k x 20k inputs.
_TORCH_CHUNK_ELEMENTS = 1 << 24


def faiss_available() -> bool:
    """True if the faiss backend can be used."""
    return faiss is not None


def _check(f: np.ndarray | torch.Tensor, name: str) -> None:
    if f.ndim != 2:
        raise DiregInputError(
            f"{name} must be a 2-D (N, C) feature array, got shape {tuple(f.shape)}"
        )
    if f.shape[0] == 0 or f.shape[1] == 0:
        raise DiregInputError(f"{name} is empty (shape {tuple(f.shape)}): no features to match")


def _to_numpy(f: np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(f, torch.Tensor):
        f = f.detach().to("cpu", torch.float32).numpy()
    return np.ascontiguousarray(f, dtype=np.float32)


def _to_torch(f: np.ndarray | torch.Tensor, device: torch.device) -> torch.Tensor:
    if isinstance(f, torch.Tensor):
        return f.detach().to(device=device, dtype=torch.float32)
    return torch.from_numpy(np.ascontiguousarray(f, dtype=np.float32)).to(device)


def _nn_faiss(fs: np.ndarray, ft: np.ndarray, k: int) -> np.ndarray:
    # faiss has its own OpenMP pool; follow torch's thread setting (train.num_threads, 1 in the
    # tests) so one knob governs both. Measured on 2 busy cores: 2 spinning faiss threads made a
    # 20k x 20k search 10x slower (6 s vs 0.6 s with 1 thread).
    assert faiss is not None  # the caller checked faiss_available()
    faiss.omp_set_num_threads(max(1, torch.get_num_threads()))
    index = faiss.IndexFlatL2(ft.shape[1])
    index.add(ft)
    _, j = index.search(fs, k)  # (N, k), nearest first
    return j.astype(np.int64)


def _nn_torch(fs: torch.Tensor, ft: torch.Tensor, k: int) -> np.ndarray:
    # argmin_j ||a - b_j||^2 = argmin_j (||b_j||^2 - 2 a.b_j): one matmul per chunk, no sqrt and no
    # ||a||^2 term (constant per row); ~10x faster than torch.cdist + argmin on CPU. This is also
    # what faiss IndexFlatL2 computes, so both backends round alike.
    rows = max(1, _TORCH_CHUNK_ELEMENTS // ft.shape[0])
    out = []
    with torch.no_grad():
        sq = (ft * ft).sum(1)
        ftt = ft.t().contiguous()
        for a in range(0, fs.shape[0], rows):
            d = torch.addmm(sq, fs[a : a + rows], ftt, beta=1.0, alpha=-2.0)
            out.append(
                d.argmin(dim=1, keepdim=True)
                if k == 1
                else d.topk(k, dim=1, largest=False, sorted=True).indices
            )
    return torch.cat(out).cpu().numpy().astype(np.int64)


def feature_correspondences(
    f_src: np.ndarray | torch.Tensor,
    f_tgt: np.ndarray | torch.Tensor,
    backend: Backend = "auto",
    k: int = 1,
) -> np.ndarray:
    """(N_src * k', 2) int64 ``[i_src, j_tgt]``: for every source row its k nearest target rows
    (L2), source-major, nearest first; ``k' = min(k, N_tgt)`` (k = 1: the paper's matching).

    ``f_src`` (N, C), ``f_tgt`` (M, C): numpy arrays or torch tensors (any device; gradients are
    not tracked). ``backend``: ``"auto"`` uses torch when either input is a CUDA tensor, else
    faiss when installed, else torch; ``"faiss"`` / ``"torch"`` force one. Ties go to the lowest
    target index in both backends up to float rounding. Empty or mismatched inputs raise
    ``DiregInputError``.
    """
    _check(f_src, "f_src")
    _check(f_tgt, "f_tgt")
    if f_src.shape[1] != f_tgt.shape[1]:
        raise DiregInputError(
            f"f_src and f_tgt must have the same feature width, got "
            f"{f_src.shape[1]} and {f_tgt.shape[1]}"
        )
    if backend not in ("auto", "faiss", "torch"):
        raise DiregInputError(
            f"matching backend must be 'auto', 'faiss' or 'torch', got {backend!r}"
        )
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise DiregInputError(f"matching top_k must be an integer >= 1, got {k!r}")
    k = int(min(k, f_tgt.shape[0]))
    on_cuda = any(isinstance(f, torch.Tensor) and f.is_cuda for f in (f_src, f_tgt))
    if backend == "auto":
        backend = "torch" if on_cuda or faiss is None else "faiss"
    if backend == "faiss":
        if faiss is None:
            raise DiregInputError(
                "matching backend 'faiss' requested but faiss is not installed "
                "(pip install faiss-cpu, or set matching.backend: torch)"
            )
        fs, ft = _to_numpy(f_src), _to_numpy(f_tgt)
        if not (np.all(np.isfinite(fs)) and np.all(np.isfinite(ft))):
            raise DiregInputError("f_src / f_tgt contain NaN or inf")
        j = _nn_faiss(fs, ft, k)
    else:
        device = torch.device("cuda") if on_cuda else torch.device("cpu")
        ts, tt = _to_torch(f_src, device), _to_torch(f_tgt, device)
        if not (torch.isfinite(ts).all() and torch.isfinite(tt).all()):
            raise DiregInputError("f_src / f_tgt contain NaN or inf")
        j = _nn_torch(ts, tt, k)
    i = np.repeat(np.arange(len(j), dtype=np.int64), j.shape[1])
    return np.stack([i, j.reshape(-1)], axis=1)


def nearest_only(corr: np.ndarray) -> np.ndarray:
    """The first (nearest) row of each source index of ``feature_correspondences`` output."""
    if len(corr) == 0:
        return corr
    first = np.ones(len(corr), bool)
    first[1:] = corr[1:, 0] != corr[:-1, 0]
    return corr[first]
