"""The one in-memory type for a scan, shared by readers, simulator, trainer and the nodes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from direg_core.errors import DiregInputError
from direg_core.grid import column_bounds, unique_rows


@dataclass
class Scan:
    """One sensor scan.

    ``points`` are (N, 3) float64 in the sensor frame ``frame_id`` (z = 0 for planar radar).
    ``features`` are (N, C) float32 per-point channels named by ``feature_names`` (e.g. ``rcs``,
    ``v_r``). Poses are ``T_map_from_sensor`` 4x4: ``coarse`` from GNSS-grade odometry (used by
    training), ``gt`` from ground truth (used by evaluation only, never by training).
    """

    points: np.ndarray
    features: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    feature_names: tuple[str, ...] = ()
    stamp_ns: int = 0
    frame_id: str = ""
    T_map_from_sensor_coarse: np.ndarray | None = None
    T_map_from_sensor_gt: np.ndarray | None = None
    drive: str = ""
    index: int = 0

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float64)
        if self.points.ndim != 2 or self.points.shape[1] not in (2, 3):
            raise DiregInputError(f"scan points must be (N, 2) or (N, 3), got {self.points.shape}")
        if self.points.shape[1] == 2:
            self.points = np.hstack([self.points, np.zeros((len(self.points), 1))])
        if self.features.size == 0:
            self.features = np.zeros((len(self.points), len(self.feature_names)), np.float32)
        self.features = np.asarray(self.features, dtype=np.float32)
        if self.features.shape != (len(self.points), len(self.feature_names)):
            raise DiregInputError(
                f"scan features must be (N={len(self.points)}, C={len(self.feature_names)}) for "
                f"feature_names {self.feature_names}, got {self.features.shape}"
            )

    def __len__(self) -> int:
        return len(self.points)

    def feature(self, name: str) -> np.ndarray:
        """One feature channel by name."""
        if name not in self.feature_names:
            raise DiregInputError(
                f"scan has no feature '{name}' (it has {list(self.feature_names)})"
            )
        return self.features[:, self.feature_names.index(name)]


@dataclass
class ScanPair:
    """A registration problem: align ``source`` to ``target``.

    ``T_prior`` is the initial guess of ``T_target_from_source`` (identity, or from the coarse
    poses); ``T_gt`` the ground truth where known (evaluation and the supervised baseline only).
    ``prior_known`` False: ``T_prior`` is a placeholder (a pairs CSV row without a prior), so
    nothing may gate or score poses by it.
    """

    source: Scan
    target: Scan
    T_prior: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_gt: np.ndarray | None = None
    name: str = ""
    prior_known: bool = True


# A cloud is 3-D when its height spans at least this fraction of its horizontal extent: a room
# (3DMatch) spans ~0.6, a planar radar scan 0 and a 3-D radar or LiDAR scan of a road ~0.1.
VOLUMETRIC_EXTENT_RATIO = 0.3
# A radar scan holds 1-3 detections per occupied 2-D voxel; a depth or LiDAR scan read as radar
# (its z taken for a feature) hundreds. Far above this the cloud is not what the setting is for.
MAX_POINTS_PER_2D_VOXEL = 50.0


def dimension_mismatch(points: np.ndarray, dim: int, voxel_size: float = 0.0) -> str | None:
    """Why ``points`` (N, 3) do not fit a ``dim``-D registration, or None where they do: a 2-D
    setting drops z, which on a volumetric cloud gives silent garbage; a 3-D one on a planar cloud
    (z constant) has no constraint along z. With ``voxel_size``, a 2-D setting also refuses a cloud
    far denser than radar (a 3-D scan whose z column was read as a feature)."""
    if len(points) < 3:
        return None
    lo, hi = column_bounds(points)
    horizontal, height = float(max(hi[0] - lo[0], hi[1] - lo[1])), float(hi[2] - lo[2])
    if dim == 2 and height > VOLUMETRIC_EXTENT_RATIO * horizontal:
        return (
            f"the cloud is 3-D (z spans {height:.2f} m against {horizontal:.2f} m in x/y) but "
            f"the registration is 2-D (voxel.dim 2, the radar setting, which drops z): use a "
            f"3-D config or checkpoint (e.g. --config 3dmatch)"
        )
    if dim == 3 and height == 0.0:
        return (
            "the cloud is planar (z is the same everywhere) but the registration is 3-D "
            "(voxel.dim 3): use the 2-D radar setting (the defaults, or a 2-D checkpoint)"
        )
    if dim == 2 and voxel_size > 0:
        cells = len(unique_rows(np.floor(points[:, :2] / voxel_size).astype(np.int64))[1])
        density = len(points) / cells
        if density > MAX_POINTS_PER_2D_VOXEL:
            return (
                f"the cloud holds {density:.0f} points per {voxel_size:g} m cell (a radar scan "
                f"holds 1-3): a dense 3-D scan under the 2-D radar setting (voxel.dim 2)? If "
                f"its columns are x, y, z, use a 3-D config or checkpoint (e.g. --config "
                f"3dmatch)"
            )
    return None
