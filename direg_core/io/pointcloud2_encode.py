"""Scans and numpy structured arrays -> sensor_msgs/PointCloud2, as rclpy or rosbags messages.

The inverse of ``pointcloud2`` (which decodes): a structured array's fields become PointFields
of the same names, types and counts. A field that PointCloud2 cannot hold is a
``PointCloud2Error`` naming it.
"""

from __future__ import annotations

import array
import functools
import sys
from typing import Any, Literal

import numpy as np

from direg_core.cloud import Scan
from direg_core.errors import PointCloud2Error
from direg_core.io.pointcloud2 import COORDINATES, DATATYPES

_DATATYPE_OF: dict[tuple[str, int], int] = {
    (dt.kind, dt.itemsize): code for code, dt in DATATYPES.items()
}


@functools.lru_cache(maxsize=1)
def default_typestore() -> Any:
    """The rosbags typestore direg writes with (ROS 2 Humble definitions; built once, ~0.2 ms)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _rosbags_types(msg_cls: type, typestore: Any | None) -> tuple[type, type, type, type]:
    """PointCloud2, PointField, Header and Time classes of a rosbags message flavour."""
    types = (typestore or default_typestore()).types
    # Prefer siblings from the class's own typestore module so equality checks stay meaningful.
    mod = sys.modules.get(getattr(msg_cls, "__module__", ""), None)

    def pick(short: str, full: str) -> type:
        return getattr(mod, short, None) or types[full]

    return (
        msg_cls,
        pick("sensor_msgs__msg__PointField", "sensor_msgs/msg/PointField"),
        pick("std_msgs__msg__Header", "std_msgs/msg/Header"),
        pick("builtin_interfaces__msg__Time", "builtin_interfaces/msg/Time"),
    )


def _resolve_msg_cls(msg_cls: Any) -> tuple[str, type]:
    """('rosbags' | 'rclpy', PointCloud2 class) from a class, 'rosbags', 'rclpy' or None."""
    if msg_cls is None or msg_cls == "rosbags":
        return "rosbags", default_typestore().types["sensor_msgs/msg/PointCloud2"]
    if msg_cls == "rclpy":
        from sensor_msgs.msg import PointCloud2

        return "rclpy", PointCloud2
    if isinstance(msg_cls, type):
        return ("rosbags" if hasattr(msg_cls, "__msgtype__") else "rclpy"), msg_cls
    raise PointCloud2Error(
        f"msg_cls must be a PointCloud2 class, 'rclpy' or 'rosbags', got {msg_cls!r}"
    )


def _field_datatype(name: str, dt: np.dtype) -> tuple[int, int]:
    """(PointField datatype, count) of one numpy field."""
    base, shape = (dt.base, dt.shape) if dt.shape else (dt, ())
    if len(shape) > 1:
        raise PointCloud2Error(
            f"field '{name}' has shape {shape}; PointCloud2 holds 1-D counts only"
        )
    code = _DATATYPE_OF.get((base.kind, base.itemsize))
    if code is None:
        raise PointCloud2Error(
            f"field '{name}' has dtype {base}, which PointCloud2 cannot hold "
            f"(int8..uint32, float32, float64)"
        )
    return code, int(shape[0]) if shape else 1


def array_to_pointcloud2(
    points: np.ndarray,
    *,
    frame_id: str = "",
    stamp_ns: int = 0,
    msg_cls: Any = None,
    big_endian: bool = False,
    row_step: int | None = None,
    is_dense: bool | None = None,
    typestore: Any | None = None,
) -> Any:
    """Encode a structured array as a PointCloud2 of the given flavour.

    The array's dtype is the point layout: its offsets and ``itemsize`` become the field offsets
    and ``point_step`` (so a padded dtype writes padded points). A 2-D array is an organised cloud
    (height, width). ``row_step`` larger than ``point_step * width`` pads every row with zeros.
    ``msg_cls``: None or 'rosbags' (rosbags ROS2_HUMBLE type, no ROS install needed), 'rclpy'
    (sensor_msgs.msg.PointCloud2) or either class. ``is_dense`` defaults to "no non-finite value".
    """
    points = np.asarray(points)
    if points.dtype.names is None:
        raise PointCloud2Error(f"expected a structured array with named fields, got {points.dtype}")
    if points.ndim not in (1, 2):
        raise PointCloud2Error(f"expected a 1-D or 2-D structured array, got shape {points.shape}")
    if stamp_ns < 0:
        raise PointCloud2Error(f"stamp_ns must be >= 0, got {stamp_ns}")
    grid = points.reshape(1, -1) if points.ndim == 1 else points
    height, width = grid.shape
    order: Literal[">", "<"] = ">" if big_endian else "<"
    names = list(points.dtype.names)
    fields = points.dtype.fields
    assert fields is not None  # a structured dtype (names checked above)
    fields_spec = []
    formats = []
    for n in names:
        dt, offset = fields[n][:2]
        code, count = _field_datatype(n, dt)
        fields_spec.append((n, offset, code, count))
        base = DATATYPES[code].newbyteorder(order)
        formats.append((base, (count,)) if dt.shape else base)
    point_step = points.dtype.itemsize
    out_dtype = np.dtype(
        {
            "names": names,
            "formats": formats,
            "offsets": [f[1] for f in fields_spec],
            "itemsize": point_step,
        }
    )
    packed = np.zeros(grid.shape, out_dtype)  # zeros: padding bytes are deterministic
    for n in names:
        packed[n] = grid[n]
    row = point_step * width
    row_step = row if row_step is None else int(row_step)
    if row_step < row:
        raise PointCloud2Error(f"row_step {row_step} is smaller than point_step * width = {row}")
    raw = np.ascontiguousarray(packed).view(np.uint8).reshape(height, row)
    if row_step > row:
        raw = np.concatenate([raw, np.zeros((height, row_step - row), np.uint8)], axis=1)
    data = np.ascontiguousarray(raw).reshape(-1)
    if is_dense is None:
        is_dense = all(
            bool(np.isfinite(grid[n]).all()) for n in names if fields[n][0].base.kind == "f"
        )
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    flavour, cls = _resolve_msg_cls(msg_cls)
    if flavour == "rosbags":
        PC, PF, Header, Time = _rosbags_types(cls, typestore)
        return PC(
            header=Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id),
            height=height,
            width=width,
            fields=[PF(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields_spec],
            is_bigendian=big_endian,
            point_step=point_step,
            row_step=row_step,
            data=data,
            is_dense=bool(is_dense),
        )
    from builtin_interfaces.msg import Time as RTime
    from sensor_msgs.msg import PointField as RPointField
    from std_msgs.msg import Header as RHeader

    buf = array.array("B")
    buf.frombytes(data.tobytes())  # rclpy's fast path: an array('B') is taken as is
    return cls(
        header=RHeader(stamp=RTime(sec=sec, nanosec=nanosec), frame_id=frame_id),
        height=height,
        width=width,
        fields=[
            RPointField(name=n, offset=int(o), datatype=d, count=c) for n, o, d, c in fields_spec
        ],
        is_bigendian=bool(big_endian),
        point_step=int(point_step),
        row_step=int(row_step),
        data=buf,
        is_dense=bool(is_dense),
    )


def scan_to_array(scan: Scan) -> np.ndarray:
    """A packed structured array: float32 x, y, z, then one float32 field per feature."""
    dtype = np.dtype([(c, "<f4") for c in COORDINATES] + [(f, "<f4") for f in scan.feature_names])
    out = np.empty(len(scan), dtype)
    for k, c in enumerate(COORDINATES):
        out[c] = scan.points[:, k]
    for k, f in enumerate(scan.feature_names):
        out[f] = scan.features[:, k]
    return out


def scan_to_pointcloud2(
    scan: Scan,
    *,
    msg_cls: Any = None,
    frame_id: str | None = None,
    stamp_ns: int | None = None,
    typestore: Any | None = None,
) -> Any:
    """Encode a ``Scan`` as PointCloud2 (float32 x, y, z + features) with its stamp and frame."""
    if len(set(scan.feature_names) | set(COORDINATES)) != len(scan.feature_names) + 3:
        raise PointCloud2Error(f"feature names {scan.feature_names} repeat or shadow x, y, z")
    return array_to_pointcloud2(
        scan_to_array(scan),
        frame_id=scan.frame_id if frame_id is None else frame_id,
        stamp_ns=scan.stamp_ns if stamp_ns is None else stamp_ns,
        msg_cls=msg_cls,
        typestore=typestore,
    )
