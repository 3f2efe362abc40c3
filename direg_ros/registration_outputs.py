"""What register_node publishes about one registration besides the pose: its covariance and the
correspondence views (markers, and the two clouds in the reference frame), built from a
``direg_core.registrar.Registration``."""

from __future__ import annotations

from typing import Any

import numpy as np

from direg_core.cloud import Scan
from direg_core.solvers.covariance import registration_covariance
from direg_core.transforms import apply
from direg_ros import messages

__all__ = ["correspondence_views", "registration_covariance"]


def correspondence_views(
    reg: Any, stamp_ns: int, frame_id: str, markers: bool, clouds: bool
) -> tuple[Any, Any, Any]:
    """(MarkerArray | None, scan cloud | None, reference cloud | None), in the reference frame;
    only what is asked for is built (the node asks for what has subscribers)."""
    if not (markers or clouds):
        return None, None, None
    src = _pad3(apply(reg.T_correction, reg.source_voxels.points))
    ref = _pad3(reg.target_voxels.points)
    marker_msg = scan_msg = ref_msg = None
    if markers:
        c = reg.correspondences
        marker_msg = messages.correspondence_markers(
            src[c[:, 0]], ref[c[:, 1]], reg.inliers, stamp_ns, frame_id
        )
    if clouds:
        from direg_core.io.pointcloud2_encode import scan_to_pointcloud2

        scan_msg, ref_msg = (
            scan_to_pointcloud2(
                Scan(points=pts), msg_cls="rclpy", frame_id=frame_id, stamp_ns=stamp_ns
            )
            for pts in (src, ref)
        )
    return marker_msg, scan_msg, ref_msg


def _pad3(points: np.ndarray) -> np.ndarray:
    """(N, D) -> (N, 3) with z = 0 for planar points."""
    return points if points.shape[1] == 3 else np.hstack([points, np.zeros((len(points), 1))])
