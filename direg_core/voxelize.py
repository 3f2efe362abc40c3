"""Points + per-point channels -> one kept point per voxel, with index maps both ways."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from direg_core.cloud import Scan, ScanPair
from direg_core.config import VoxelConfig
from direg_core.errors import DiregInputError
from direg_core.grid import unique_rows
from direg_core.transforms import apply, se2


@dataclass
class Voxels:
    """A voxelised cloud.

    ``coords`` (M, D) int64 integer voxel coordinates; ``points`` (M, D) float64 the kept input
    point of each voxel (the first one in input order, as FCGF's ``ME.utils.sparse_quantize``);
    ``features`` (M, C) float32 normalised channels of that point; ``kept`` (M,) its index in the
    input; ``point_to_voxel`` (N,) the voxel of every input point.
    """

    coords: np.ndarray
    points: np.ndarray
    features: np.ndarray
    kept: np.ndarray
    point_to_voxel: np.ndarray
    voxel_size: float

    def __len__(self) -> int:
        return len(self.coords)


def voxelize_points(points: np.ndarray, features: np.ndarray, voxel_size: float) -> Voxels:
    """Quantise (N, D) points at ``voxel_size``, keeping the first point of each voxel."""
    if points.ndim != 2 or len(points) == 0:
        raise DiregInputError(f"cannot voxelise an empty or non-2-D point array {points.shape}")
    if not np.all(np.isfinite(points)):
        raise DiregInputError("points contain NaN or inf; filter them before voxelising")
    coords = np.floor(points / voxel_size).astype(np.int64)
    kept_coords, kept, inverse = unique_rows(coords)
    return Voxels(
        coords=kept_coords,
        points=points.take(kept, 0),
        features=features.take(kept, 0),
        kept=kept,
        point_to_voxel=inverse,
        voxel_size=voxel_size,
    )


def input_features(scan: Scan, cfg: VoxelConfig) -> np.ndarray:
    """The network's (N, C) input channels of a scan: configured fields normalised, else ones."""
    if not cfg.feature_fields:
        return np.ones((len(scan), 1), np.float32)
    missing = [f for f in cfg.feature_fields if f not in scan.feature_names]
    if missing:
        raise DiregInputError(
            f"cloud lacks feature field(s) {missing} that the model needs "
            f"(it has {list(scan.feature_names)}; config voxel.feature_fields)"
        )
    cols = [
        (scan.feature(f) - o) / s
        for f, o, s in zip(cfg.feature_fields, cfg.feature_offset, cfg.feature_scale)
    ]
    return np.stack(cols, axis=1).astype(np.float32)


def voxelize_scan(scan: Scan, cfg: VoxelConfig, T: np.ndarray | None = None) -> Voxels:
    """Voxelise a scan in D = cfg.dim, optionally after applying the 4x4 transform ``T``.

    2-D drops z (the radar is planar); 3-D keeps it.
    """
    pts = scan.points if T is None else scan.points @ T[:3, :3].T + T[:3, 3]
    return voxelize_points(pts[:, : cfg.dim], input_features(scan, cfg), cfg.voxel_size)


def voxelize_pair(
    pair: ScanPair,
    cfg: VoxelConfig,
    source_frame: str,
    voxelize: Callable[[Scan], Voxels] | None = None,
) -> tuple[Voxels, Voxels]:
    """The network's view of a pair: each scan voxelised in its own frame (``voxelize``, default
    ``voxelize_scan``), the source's kept points then moved by ``T_prior`` into the target's
    frame, where matching and RANSAC work. A scan's voxels, so its features, are then the same in
    every pair it is part of: a stream registers each scan twice and can compute them once.
    ``source_frame="prior"`` (``registrar.source_frame``): the source voxelised after ``T_prior``
    instead (the paper's)."""
    own = voxelize or (lambda scan: voxelize_scan(scan, cfg))
    if source_frame == "prior":  # the paper's: the network sees the source after the prior
        return voxelize_scan(pair.source, cfg, pair.T_prior), own(pair.target)
    source = own(pair.source)
    moved = apply(pair.T_prior, pair.source.points[source.kept])[:, : cfg.dim]
    return replace(source, points=moved), own(pair.target)


def rotated_source_views(
    pair: ScanPair,
    cfg: VoxelConfig,
    source_frame: str,
    views: int,
    turned: Callable[[Scan, int, int], Voxels] | None = None,
) -> list[Voxels]:
    """The source as ``voxelize_pair`` gives it, but turned about its sensor by ``360 j / views``
    degrees first (j = 1 .. views - 1; ``registrar.views``). Only what the network sees turns:
    each view's kept points are placed by ``T_prior`` as the unturned source's are, so every
    view's correspondences, and so its pose, are in one frame. ``turned(scan, j, views)``: view
    j voxelised in the scan's own frame (default ``turned_view``), for the ``"own"`` source frame,
    where a view does not depend on the pair."""
    own = turned or (lambda scan, j, n: turned_view(scan, cfg, j, n))
    out = []
    for j in range(1, views):
        if source_frame == "prior":
            vox = voxelize_scan(pair.source, cfg, pair.T_prior @ _turn(j, views))
        else:
            vox = own(pair.source, j, views)
        moved = apply(pair.T_prior, pair.source.points[vox.kept])[:, : cfg.dim]
        out.append(replace(vox, points=moved))
    return out


def turned_view(scan: Scan, cfg: VoxelConfig, j: int, views: int) -> Voxels:
    """``scan`` voxelised in its own frame turned about its sensor by ``360 j / views`` deg."""
    return voxelize_scan(scan, cfg, _turn(j, views))


def _turn(j: int, views: int) -> np.ndarray:
    return se2(0.0, 0.0, 2 * np.pi * j / views)
