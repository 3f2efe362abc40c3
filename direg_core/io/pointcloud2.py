"""sensor_msgs/PointCloud2 -> numpy structured arrays and ``Scan``, for rclpy and rosbags messages.

One decoder serves the trainer, the nodes and the bag reader. It is duck-typed on the message's
attributes (``height``, ``width``, ``fields`` [``name``, ``offset``, ``datatype``, ``count``],
``is_bigendian``, ``point_step``, ``row_step``, ``data``, ``header``), so an rclpy message (``data``
an ``array.array('B')``), a rosbags message (``data`` a numpy uint8 array) or any look-alike decode
the same way. The message layout becomes one numpy structured dtype whose ``itemsize`` is
``point_step`` and whose row stride is ``row_step``: padding inside a point and at the end of a row,
big-endian data and organised (height > 1) clouds are read in place, without a per-point loop.

Every layout problem raises ``PointCloud2Error`` naming the field or size that is wrong; the
decoder never returns values other than those encoded. Encoding is in ``pointcloud2_encode``.
"""

from __future__ import annotations

import operator
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from direg_core.cloud import Scan
from direg_core.errors import PointCloud2Error

# sensor_msgs/PointField datatype constants -> numpy scalar type (byte order applied later).
DATATYPES: dict[int, np.dtype] = {
    1: np.dtype(np.int8),
    2: np.dtype(np.uint8),
    3: np.dtype(np.int16),
    4: np.dtype(np.uint16),
    5: np.dtype(np.int32),
    6: np.dtype(np.uint32),
    7: np.dtype(np.float32),
    8: np.dtype(np.float64),
}
DATATYPE_NAMES: dict[int, str] = {
    1: "INT8",
    2: "UINT8",
    3: "INT16",
    4: "UINT16",
    5: "INT32",
    6: "UINT32",
    7: "FLOAT32",
    8: "FLOAT64",
}

# Vendors name the same channel differently; the first alias present (in this order) is read as
# the canonical name. Strength: ARS408 'rcs', Continental/Bosch 'amplitude', TI mmWave 'snr',
# Velodyne/Ouster 'intensity'. Radial velocity: 'v_r', 'doppler', 'velocity', 'range_rate'.
FEATURE_ALIASES: dict[str, tuple[str, ...]] = {
    "rcs": ("rcs", "amplitude", "snr", "intensity"),
    "v_r": ("v_r", "doppler", "velocity", "range_rate"),
}
COORDINATES = ("x", "y", "z")


# ---------------------------------------------------------------------------------------------
# Layout: message fields -> structured dtype
# ---------------------------------------------------------------------------------------------
def _attr(msg: Any, name: str) -> Any:
    try:
        return getattr(msg, name)
    except AttributeError:
        raise PointCloud2Error(
            f"message has no attribute '{name}'; not a sensor_msgs/PointCloud2 "
            f"({type(msg).__name__})"
        ) from None


def _uint(value: Any, what: str) -> int:
    """A non-negative integer message field (numpy integers allowed, bools and floats not)."""
    if isinstance(value, bool):
        raise PointCloud2Error(f"{what} must be an unsigned integer, got {value!r}")
    try:
        v = operator.index(value)
    except TypeError:
        raise PointCloud2Error(f"{what} must be an unsigned integer, got {value!r}") from None
    if v < 0:
        raise PointCloud2Error(f"{what} must be >= 0, got {v}")
    return v


def message_dtype(fields: Sequence[Any], point_step: int, big_endian: bool) -> np.dtype:
    """The structured dtype of one point as laid out in the message (``itemsize == point_step``).

    A field with ``count > 1`` becomes a sub-array of that length.
    """
    order: Literal[">", "<"] = ">" if big_endian else "<"
    names: list[str] = []
    formats: list[Any] = []
    offsets: list[int] = []
    try:
        field_list = list(fields)
    except TypeError:
        raise PointCloud2Error(f"fields must be a sequence of PointField, got {fields!r}") from None
    if not field_list:
        raise PointCloud2Error("message has no fields")
    for f in field_list:
        name = _attr(f, "name")
        if not isinstance(name, str) or not name:
            raise PointCloud2Error(f"field name must be a non-empty string, got {name!r}")
        if name in names:
            raise PointCloud2Error(f"field '{name}' appears twice")
        datatype = _attr(f, "datatype")
        if (
            isinstance(datatype, bool)
            or not isinstance(datatype, (int, np.integer))
            or int(datatype) not in DATATYPES
        ):
            valid = ", ".join(f"{k}={v}" for k, v in DATATYPE_NAMES.items())
            raise PointCloud2Error(
                f"field '{name}' has unknown datatype {datatype!r} (valid: {valid})"
            )
        count = _uint(_attr(f, "count"), f"field '{name}' count")
        if count == 0:
            raise PointCloud2Error(f"field '{name}' has count 0")
        offset = _uint(_attr(f, "offset"), f"field '{name}' offset")
        base = DATATYPES[int(datatype)]
        size = base.itemsize * count
        if offset + size > point_step:
            raise PointCloud2Error(
                f"field '{name}' (offset {offset}, {size} bytes) extends past "
                f"point_step {point_step}"
            )
        fmt = base.newbyteorder(order)
        names.append(name)
        formats.append((fmt, (count,)) if count > 1 else fmt)
        offsets.append(offset)
    try:
        return np.dtype(
            {"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}
        )
    except (ValueError, TypeError, OverflowError) as e:
        raise PointCloud2Error(
            f"point layout (point_step {point_step}) is not representable: {e}"
        ) from None


def _buffer(data: Any) -> np.ndarray:
    """The message's bytes as a flat uint8 array, without copying where the buffer allows."""
    if isinstance(data, np.ndarray):
        if data.dtype != np.uint8:
            raise PointCloud2Error(f"data must be uint8, got a {data.dtype} array")
        return data.reshape(-1)
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except (TypeError, ValueError, BufferError):
        pass
    # A plain list of ints (rclpy accepts one); reject anything that is not bytes in value.
    try:
        arr = np.asarray(data)
    except Exception:  # noqa: BLE001 - any failure here means 'not bytes'
        raise PointCloud2Error(f"data is not a byte buffer ({type(data).__name__})") from None
    if arr.size == 0:
        return np.zeros(0, np.uint8)
    if arr.dtype.kind not in "iu" or arr.min() < 0 or arr.max() > 255:
        raise PointCloud2Error(f"data is not a byte buffer ({type(data).__name__} of {arr.dtype})")
    return arr.astype(np.uint8).reshape(-1)


def _layout_view(msg: Any, allow_empty: bool) -> np.ndarray:
    """A read-only (height, width) structured view of the message's points (message byte order)."""
    height = _uint(_attr(msg, "height"), "height")
    width = _uint(_attr(msg, "width"), "width")
    point_step = _uint(_attr(msg, "point_step"), "point_step")
    row_step = _uint(_attr(msg, "row_step"), "row_step")
    big_endian = bool(_attr(msg, "is_bigendian"))
    dtype = message_dtype(_attr(msg, "fields"), point_step, big_endian)
    names = dtype.names or ()
    for c in ("x", "y"):
        if c not in names:
            raise PointCloud2Error(f"cloud has no '{c}' field (fields: {', '.join(names)})")
    for c in COORDINATES:
        if c in names and dtype[c].shape != ():
            raise PointCloud2Error(
                f"coordinate field '{c}' has count {dtype[c].shape[0]}; expected 1"
            )
    if width * height == 0 and not allow_empty:
        raise PointCloud2Error(f"empty cloud (width {width} x height {height})")
    if row_step < point_step * width:
        raise PointCloud2Error(
            f"row_step {row_step} is smaller than point_step * width = {point_step} * {width}"
        )
    buf = _buffer(_attr(msg, "data"))
    if len(buf) < row_step * height:
        raise PointCloud2Error(
            f"data has {len(buf)} bytes; row_step * height = {row_step} * "
            f"{height} = {row_step * height} expected"
        )
    if width * height == 0:
        return np.zeros((height, width), dtype)
    try:
        return np.ndarray(
            shape=(height, width), dtype=dtype, buffer=buf, offset=0, strides=(row_step, point_step)
        )
    except (ValueError, TypeError, OverflowError) as e:
        raise PointCloud2Error(
            f"cannot lay out {height} x {width} points of {point_step} bytes "
            f"(row_step {row_step}) over {len(buf)} bytes: {e}"
        ) from None


def _native(dt: np.dtype) -> np.dtype:
    return (
        dt.newbyteorder("=") if dt.shape == () else np.dtype((dt.base.newbyteorder("="), dt.shape))
    )


def pointcloud2_to_array(msg: Any, *, allow_empty: bool = False) -> np.ndarray:
    """Decode a PointCloud2 into a packed, native-endian structured array (all points, as stored).

    The shape is ``(height, width)`` for an organised cloud (height > 1), ``(width,)`` otherwise
    (ros_numpy's convention). Fields keep their message names and order; ``count > 1`` fields are
    sub-arrays. Non-finite points are kept here; ``pointcloud2_to_scan`` filters them.
    """
    view = _layout_view(msg, allow_empty)
    names = view.dtype.names or ()
    out = np.empty(view.shape, np.dtype([(n, _native(view.dtype[n])) for n in names]))
    for n in names:
        out[n] = view[n]
    return out if view.shape[0] > 1 else out.reshape(-1)


# ---------------------------------------------------------------------------------------------
# Scan
# ---------------------------------------------------------------------------------------------
def alias_group(name: str) -> tuple[str, ...]:
    """The names a feature may be stored under, in lookup order (``name`` itself first)."""
    low = name.lower()
    group = next((g for g in FEATURE_ALIASES.values() if low in g), ())
    return (low, *(g for g in group if g != low))


def resolve_feature_field(requested: str, available: Sequence[str]) -> str | None:
    """The field that holds feature ``requested``: itself, else the first alias present.

    Matching is case-insensitive (``RCS``, ``Intensity``); ``None`` if no field matches.
    """
    if requested in available:
        return requested
    by_lower = {a.lower(): a for a in available}
    return next((by_lower[c] for c in alias_group(requested) if c in by_lower), None)


def default_feature_map(available: Sequence[str]) -> dict[str, str]:
    """All non-coordinate fields as {feature name: field name}, aliases given canonical names.

    The first strength alias present is named 'rcs' and the first velocity alias 'v_r'; other
    fields (and further aliases) keep their own names.
    """
    out: dict[str, str] = {}
    taken: set[str] = set()
    for canonical in FEATURE_ALIASES:
        field = resolve_feature_field(canonical, available)
        if field is not None and field not in COORDINATES:
            out[canonical] = field
            taken.add(field)
    for name in available:
        if name not in COORDINATES and name not in taken and name not in out:
            out[name] = name
    return out


def _stamp_and_frame(msg: Any) -> tuple[int, str]:
    header = getattr(msg, "header", None)
    if header is None:
        return 0, ""
    stamp = getattr(header, "stamp", None)
    try:
        stamp_ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec) if stamp is not None else 0
    except (AttributeError, TypeError, ValueError):
        raise PointCloud2Error(
            f"header.stamp is not a builtin_interfaces/Time: {stamp!r}"
        ) from None
    frame = getattr(header, "frame_id", "")
    return stamp_ns, frame if isinstance(frame, str) else str(frame)


def pointcloud2_to_scan(
    msg: Any,
    feature_names: Sequence[str] | None = None,
    *,
    allow_empty: bool = False,
    drive: str = "",
    index: int = 0,
) -> Scan:
    """Decode a PointCloud2 into a ``Scan`` (points x, y, z float64 with z = 0 when absent).

    ``feature_names`` picks the per-point channels by name, aliases resolved (asking for 'rcs'
    reads an 'intensity' field when that is what the cloud has); ``None`` takes every
    non-coordinate field (``default_feature_map``), a ``count > 1`` field as ``name_0, name_1 …``.
    A point is dropped when any used column is non-finite after conversion (float64 points,
    float32 features), whatever ``is_dense`` says. An empty result raises unless ``allow_empty``.
    """
    view = _layout_view(msg, allow_empty).reshape(-1)
    names = view.dtype.names or ()
    if feature_names is None:
        fmap = default_feature_map(names)
    else:
        fmap = {}
        for req in feature_names:
            field = resolve_feature_field(req, names)
            if field is None:
                raise PointCloud2Error(
                    f"cloud has no field for feature '{req}' (looked for "
                    f"{', '.join(alias_group(req))}; fields: {', '.join(names)})"
                )
            fmap[req] = field
    n = view.shape[0]
    points = np.zeros((n, 3), np.float64)
    with np.errstate(invalid="ignore"):  # signalling NaNs in the data; masked below
        for k, c in enumerate(COORDINATES):
            if c in names:
                points[:, k] = view[c]
    cols: list[np.ndarray] = []
    out_names: list[str] = []
    for feat, field in fmap.items():
        # A float64 beyond float32 becomes inf (then masked); signalling NaNs are masked too.
        with np.errstate(over="ignore", invalid="ignore"):
            col = view[field].astype(np.float32)
        if col.ndim == 1:
            cols.append(col)
            out_names.append(feat)
        else:
            cols.extend(col[:, j] for j in range(col.shape[1]))
            out_names.extend(f"{feat}_{j}" for j in range(col.shape[1]))
    features = np.stack(cols, axis=1) if cols else np.zeros((n, 0), np.float32)
    # One mask over every used column: a point with a NaN rcs is as unusable as one with a NaN x.
    # Built column by column: 1-D isfinite is ~10x faster than isfinite(2-D).all(axis=1).
    finite = np.ones(n, bool)
    for col in (*points.T, *features.T):
        finite &= np.isfinite(col)
    if not finite.all():
        points, features = points[finite], features[finite]
    if len(points) == 0 and not allow_empty:
        raise PointCloud2Error(f"cloud has no finite points ({n} stored)")
    stamp_ns, frame = _stamp_and_frame(msg)
    return Scan(
        points=points,
        features=features,
        feature_names=tuple(out_names),
        stamp_ns=stamp_ns,
        frame_id=frame,
        drive=drive,
        index=index,
    )
