"""Keyframe bookkeeping of ``pairing: consecutive``: which scan the next one registers against, and
the odometry chain those registrations build.

Each scan is registered against the current keyframe (``T_keyframe_from_scan``). A scan becomes the
new keyframe once the motion since the keyframe exceeds a distance or an angle, measured on the
coarse poses where an initial guess exists (as the issue asks: "N m / deg of coarse motion") and on
the registered motion otherwise. After ``reset_after_failures`` failures in a row, or when stamps
run backwards, the current scan becomes the keyframe without a registration: the chain then goes on
from the coarse motion where it is known, else from the last pose (a gap the diagnostics report).
Plain Python over ``direg_core`` types; no rclpy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from direg_core.cloud import Scan
from direg_core.transforms import invert, rotation_error_deg


@dataclass
class Keyframe:
    """The reference scan and where it sits in the odometry frame (sensor poses)."""

    scan: Scan
    T_odom_from_sensor: np.ndarray
    T_map_from_sensor_coarse: np.ndarray | None
    # 6x6 covariance (x y z roll pitch yaw, odom frame) of T_odom_from_sensor.
    covariance: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))


def rotate_covariance(cov: np.ndarray, R: np.ndarray) -> np.ndarray:
    """A 6x6 (translation, rotation) covariance expressed in a frame rotated by ``R``."""
    A = np.zeros((6, 6))
    A[:3, :3] = A[3:, 3:] = R
    return A @ cov @ A.T


def motion_exceeds(T_a_from_b: np.ndarray, distance_m: float, angle_deg: float) -> bool:
    """True when a relative motion is at least ``distance_m`` or ``angle_deg`` (either > 0 set)."""
    dist = float(np.linalg.norm(T_a_from_b[:3, 3]))
    angle = rotation_error_deg(T_a_from_b, np.eye(4))
    return dist >= distance_m or angle >= angle_deg


class KeyframeTracker:
    """Keyframe selection and odometry chaining for a stream of scans in stamp order."""

    def __init__(self, distance_m: float, angle_deg: float, reset_after_failures: int) -> None:
        self.distance_m = float(distance_m)
        self.angle_deg = float(angle_deg)
        self.reset_after_failures = max(1, int(reset_after_failures))
        self.keyframe: Keyframe | None = None
        self.consecutive_failures = 0
        self.keyframes = 0
        self.resets = 0
        # Pose of the last scan placed in the odometry frame (a reset continues from it).
        self.T_odom_from_sensor_last = np.eye(4)
        self.covariance_last = np.zeros((6, 6))

    def guess(self, T_map_from_scan_coarse: np.ndarray | None) -> np.ndarray | None:
        """``T_keyframe_from_scan`` from the coarse poses where both exist, else None."""
        kf = self.keyframe
        if kf is None or kf.T_map_from_sensor_coarse is None or T_map_from_scan_coarse is None:
            return None
        return invert(kf.T_map_from_sensor_coarse) @ T_map_from_scan_coarse

    def prior(self, T_map_from_scan_coarse: np.ndarray | None) -> np.ndarray:
        """``guess``, or the identity where there is none."""
        T = self.guess(T_map_from_scan_coarse)
        return np.eye(4) if T is None else T

    def start(
        self,
        scan: Scan,
        T_map_from_scan_coarse: np.ndarray | None,
        T_odom_from_sensor: np.ndarray | None = None,
    ) -> None:
        """Make ``scan`` the keyframe (the first scan, or a reset), placed at the given pose."""
        T = self.T_odom_from_sensor_last if T_odom_from_sensor is None else T_odom_from_sensor
        self.keyframe = Keyframe(
            scan, T.copy(), T_map_from_scan_coarse, self.covariance_last.copy()
        )
        self.T_odom_from_sensor_last = T.copy()
        self.keyframes += 1

    def accept(
        self,
        scan: Scan,
        T_keyframe_from_scan: np.ndarray,
        T_map_from_scan_coarse: np.ndarray | None,
        covariance: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, bool]:
        """A successful registration (``covariance`` of it in the keyframe's frame): return the
        scan's odometry pose, that pose's covariance, and whether the scan became the keyframe.

        Covariances add along the chain, each rotated into the odometry frame (first order, the
        lever-arm terms left out).
        """
        assert self.keyframe is not None
        self.consecutive_failures = 0
        kf = self.keyframe
        T_odom = kf.T_odom_from_sensor @ T_keyframe_from_scan
        cov = kf.covariance + (
            np.zeros((6, 6))
            if covariance is None
            else rotate_covariance(covariance, kf.T_odom_from_sensor[:3, :3])
        )
        self.T_odom_from_sensor_last = T_odom
        self.covariance_last = cov
        coarse = self.prior(T_map_from_scan_coarse)
        motion = (
            coarse
            if (
                T_map_from_scan_coarse is not None
                and self.keyframe.T_map_from_sensor_coarse is not None
            )
            else T_keyframe_from_scan
        )
        if motion_exceeds(motion, self.distance_m, self.angle_deg):
            self.keyframe = Keyframe(scan, T_odom.copy(), T_map_from_scan_coarse, cov.copy())
            self.keyframes += 1
            return T_odom, cov, True
        return T_odom, cov, False

    def reject(self, scan: Scan, T_map_from_scan_coarse: np.ndarray | None) -> bool:
        """A failed registration: count it; return True when it reset the keyframe to ``scan``."""
        self.consecutive_failures += 1
        if self.keyframe is None or self.consecutive_failures < self.reset_after_failures:
            return False
        self.reset(scan, T_map_from_scan_coarse)
        return True

    def reset(self, scan: Scan, T_map_from_scan_coarse: np.ndarray | None) -> None:
        """Restart the chain at ``scan``: dead-reckon on the coarse motion where known."""
        T = self.T_odom_from_sensor_last
        if (
            self.keyframe is not None
            and self.keyframe.T_map_from_sensor_coarse is not None
            and T_map_from_scan_coarse is not None
        ):
            T = self.keyframe.T_odom_from_sensor @ self.prior(T_map_from_scan_coarse)
        self.resets += 1
        self.consecutive_failures = 0
        self.start(scan, T_map_from_scan_coarse, T)
