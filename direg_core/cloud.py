"""The one in-memory type for a scan, shared by readers, the simulator, the trainer and the nodes."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from direg_core.errors import DiregInputError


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
                f"feature_names {self.feature_names}, got {self.features.shape}")

    def __len__(self) -> int:
        return len(self.points)

    def feature(self, name: str) -> np.ndarray:
        """One feature channel by name."""
        if name not in self.feature_names:
            raise DiregInputError(f"scan has no feature '{name}' (it has {list(self.feature_names)})")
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
