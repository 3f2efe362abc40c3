"""PointCloud2 <-> numpy: round trips for every layout and flavour, and a fuzzed decoder."""

from __future__ import annotations

import math
import os
import struct
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from direg_core.cloud import Scan
from direg_core.errors import PointCloud2Error
from direg_core.io.pointcloud2 import DATATYPES, pointcloud2_to_array, pointcloud2_to_scan
from direg_core.io.pointcloud2_encode import (
    array_to_pointcloud2,
    default_typestore,
    scan_to_pointcloud2,
)

rclpy_msg = pytest.importorskip("sensor_msgs.msg", reason="rclpy sensor_msgs wheels absent")
ROSBAGS_PC2 = default_typestore().types["sensor_msgs/msg/PointCloud2"]
FLAVOURS = {"rosbags": ROSBAGS_PC2, "rclpy": rclpy_msg.PointCloud2}
# 400 examples take ~3 s; DIREG_FUZZ_EXAMPLES=5000 is the deeper run (passes, ~20 s).
FUZZ_EXAMPLES = int(os.environ.get("DIREG_FUZZ_EXAMPLES", "400"))


def _random_values(dt: np.dtype, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    if dt.kind == "f":
        return rng.normal(0, 100, shape).astype(dt)
    info = np.iinfo(dt)
    return rng.integers(info.min, info.max, shape, endpoint=True, dtype=dt)


def _layout(code: int, count: int, pad: int) -> np.dtype:
    """x, y (float32), one field of the datatype under test (with count), z, then `pad` bytes."""
    base = DATATYPES[code]
    f = (base, (count,)) if count > 1 else base
    names = ["x", "y", "val", "z"]
    formats = ["<f4", "<f4", f, "<f8"]
    offsets = [0, 4, 8, 8 + base.itemsize * count + 3]  # +3: an odd gap, so z is unaligned
    return np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": offsets[-1] + 8 + pad}
    )


@pytest.mark.parametrize("flavour", sorted(FLAVOURS))
@pytest.mark.parametrize("code", sorted(DATATYPES))
@pytest.mark.parametrize("big_endian", [False, True])
def test_round_trip_every_datatype(flavour: str, code: int, big_endian: bool) -> None:
    rng = np.random.default_rng(code)
    for count, pad, shape, row_pad in [(1, 0, (7,), 0), (3, 5, (3, 4), 6), (2, 1, (1, 1), 0)]:
        dt = _layout(code, count, pad)
        arr = np.zeros(shape, dt)
        for n in dt.names:
            sub = dt.fields[n][0]
            arr[n] = _random_values(sub.base, shape + sub.shape, rng)
        width = shape[-1]
        row_step = dt.itemsize * width + row_pad
        msg = array_to_pointcloud2(
            arr,
            frame_id="radar",
            stamp_ns=5_000_000_123,
            msg_cls=FLAVOURS[flavour],
            big_endian=big_endian,
            row_step=row_step,
        )
        assert isinstance(msg, FLAVOURS[flavour])
        assert msg.point_step == dt.itemsize and msg.row_step == row_step
        assert msg.height == (shape[0] if len(shape) == 2 else 1)
        assert bool(msg.is_bigendian) == big_endian
        back = pointcloud2_to_array(msg)
        expected_shape = shape if len(shape) == 2 and shape[0] > 1 else (int(np.prod(shape)),)
        assert back.shape == expected_shape
        assert back.dtype.names == dt.names
        for n in dt.names:
            assert back.dtype[n].base.isnative
            np.testing.assert_array_equal(back[n], arr[n].reshape(back[n].shape))
        scan = pointcloud2_to_scan(msg)
        assert scan.stamp_ns == 5_000_000_123 and scan.frame_id == "radar"
        flat = arr.reshape(-1)
        np.testing.assert_array_equal(scan.points[:, 0], flat["x"].astype(np.float64))
        np.testing.assert_array_equal(scan.points[:, 2], flat["z"])
        vals = flat["val"].reshape(len(flat), -1).astype(np.float32)
        names = ("val",) if count == 1 else tuple(f"val_{j}" for j in range(count))
        assert scan.feature_names == names
        np.testing.assert_array_equal(scan.features, vals)


def test_rosbags_cdr_round_trip() -> None:
    ts = default_typestore()
    scan = Scan(
        points=np.random.default_rng(0).normal(size=(50, 3)),
        features=np.arange(100, dtype=np.float32).reshape(50, 2),
        feature_names=("rcs", "v_r"),
        stamp_ns=1_700_000_000_000_000_001,
        frame_id="radar",
    )
    raw = ts.serialize_cdr(scan_to_pointcloud2(scan), "sensor_msgs/msg/PointCloud2")
    msg = ts.deserialize_cdr(raw, "sensor_msgs/msg/PointCloud2")
    assert isinstance(msg.data, np.ndarray)
    back = pointcloud2_to_scan(msg, ("rcs", "v_r"))
    np.testing.assert_array_equal(back.points, scan.points.astype(np.float32))
    np.testing.assert_array_equal(back.features, scan.features)
    assert back.stamp_ns == scan.stamp_ns


def test_rclpy_serialization_round_trip() -> None:
    serialization = pytest.importorskip("rclpy.serialization")
    scan = Scan(
        points=np.ones((4, 3)),
        features=np.full((4, 1), 7, np.float32),
        feature_names=("rcs",),
        stamp_ns=42,
        frame_id="r",
    )
    msg = scan_to_pointcloud2(scan, msg_cls="rclpy")
    raw = serialization.serialize_message(msg)
    back = serialization.deserialize_message(raw, rclpy_msg.PointCloud2)
    out = pointcloud2_to_scan(back)
    np.testing.assert_array_equal(out.features, scan.features)
    assert out.stamp_ns == 42 and out.frame_id == "r"


def _msg(
    fields: list[tuple[str, int, int, int]],
    width: int,
    height: int = 1,
    point_step: int | None = None,
    row_step: int | None = None,
    data: bytes | None = None,
    big: bool = False,
) -> SimpleNamespace:
    ps = (
        point_step
        if point_step is not None
        else max(o + DATATYPES[d].itemsize * c for _, o, d, c in fields)
    )
    rs = row_step if row_step is not None else ps * width
    return SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=2), frame_id="f"),
        height=height,
        width=width,
        is_bigendian=big,
        point_step=ps,
        row_step=rs,
        fields=[SimpleNamespace(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
        data=bytes(rs * height) if data is None else data,
        is_dense=True,
    )


XY = [("x", 0, 7, 1), ("y", 4, 7, 1)]


@pytest.mark.parametrize(
    "msg, words",
    [
        (_msg(XY, 4, data=bytes(31)), "data has 31 bytes"),
        (_msg(XY, 4, row_step=31), "row_step 31 is smaller"),
        (_msg(XY + [("rcs", 6, 7, 1)], 2, point_step=8), "'rcs' (offset 6, 4 bytes) extends past"),
        (_msg(XY + [("rcs", 8, 9, 1)], 2, point_step=12), "unknown datatype 9"),
        (_msg(XY + [("rcs", 8, 7, 0)], 2, point_step=12), "'rcs' has count 0"),
        (_msg([("x", 0, 7, 1), ("z", 4, 7, 1)], 2), "no 'y' field"),
        (_msg(XY, 0), "empty cloud"),
        (_msg([], 1, point_step=8), "no fields"),
        (_msg(XY + [("x", 8, 7, 1)], 1), "'x' appears twice"),
        (_msg([("x", 0, 7, 2), ("y", 8, 7, 1)], 1), "'x' has count 2"),
    ],
)
def test_bad_messages_name_the_problem(msg: SimpleNamespace, words: str) -> None:
    with pytest.raises(PointCloud2Error, match=words.replace("(", r"\(").replace(")", r"\)")):
        pointcloud2_to_scan(msg)


def test_not_a_message() -> None:
    with pytest.raises(PointCloud2Error, match="no attribute"):
        pointcloud2_to_scan(object())


@pytest.mark.parametrize(
    "change, words",
    [
        ({"height": -1}, "height must be >= 0"),
        ({"width": 1.5}, "width must be an unsigned integer"),
        ({"point_step": True}, "point_step must be an unsigned"),
        ({"data": None}, "not a byte buffer"),
        ({"data": [1, 300]}, "not a byte buffer"),
        ({"data": np.zeros(8, np.float32)}, "must be uint8"),
        ({"fields": None}, "fields must be a sequence"),
        ({"header": SimpleNamespace(stamp="now")}, "header.stamp"),
    ],
)
def test_wrong_types_raise_pointcloud2error(change: dict, words: str) -> None:
    msg = _msg(XY, 1)
    for k, v in change.items():
        setattr(msg, k, v)
    with pytest.raises(PointCloud2Error, match=words):
        pointcloud2_to_scan(msg)
    bad_field = _msg([("x", 0, None, 1), ("y", 4, 7, 1)], 1, point_step=8)
    with pytest.raises(PointCloud2Error, match="unknown datatype None"):
        pointcloud2_to_scan(bad_field)


def test_nonfinite_mask_and_aliases() -> None:
    arr = np.zeros(
        5,
        [
            ("x", "<f4"),
            ("y", "<f4"),
            ("intensity", "<f4"),
            ("doppler", "<f8"),
            ("ring", "<u2"),
            ("t", "<f4"),
        ],
    )
    arr["x"] = [0, 1, np.nan, 3, 4]
    arr["intensity"] = [1, 2, 3, np.inf, 5]
    arr["doppler"] = [0, 0, 0, 0, 1e300]  # overflows float32: not finite once converted
    arr["t"] = [np.nan, 0, 0, 0, 0]  # unused below: must not drop point 0
    msg = array_to_pointcloud2(arr, is_dense=True)  # is_dense lies; the mask does not trust it
    scan = pointcloud2_to_scan(msg, ("rcs", "v_r"))
    assert scan.feature_names == ("rcs", "v_r")
    np.testing.assert_array_equal(scan.points[:, 0], [0, 1])
    np.testing.assert_array_equal(scan.points[:, 2], 0)  # z absent -> 0
    np.testing.assert_array_equal(scan.feature("rcs"), [1, 2])
    full = pointcloud2_to_scan(msg)  # every field: 't' now counts, drops point 0 too
    assert full.feature_names == ("rcs", "v_r", "ring", "t")
    np.testing.assert_array_equal(full.points[:, 0], [1])
    with pytest.raises(PointCloud2Error, match="no field for feature 'elevation'.*fields: x, y"):
        pointcloud2_to_scan(msg, ("snr", "elevation"))
    no_strength = array_to_pointcloud2(np.zeros(1, [("x", "<f4"), ("y", "<f4")]))
    with pytest.raises(PointCloud2Error, match="'rcs' \\(looked for rcs, amplitude, snr"):
        pointcloud2_to_scan(no_strength, ("rcs",))
    assert pointcloud2_to_scan(msg, ("snr",)).feature_names == ("snr",)  # alias of intensity


def test_alias_priority_and_case() -> None:
    arr = np.zeros(2, [("x", "<f4"), ("y", "<f4"), ("SNR", "<f4"), ("Amplitude", "<f4")])
    arr["Amplitude"] = 3
    scan = pointcloud2_to_scan(array_to_pointcloud2(arr))
    assert scan.feature_names == ("rcs", "SNR")  # amplitude outranks snr; snr keeps its name
    np.testing.assert_array_equal(scan.feature("rcs"), 3)


def test_encode_rejects_unsupported_dtypes() -> None:
    with pytest.raises(PointCloud2Error, match="'t' has dtype int64"):
        array_to_pointcloud2(np.zeros(2, [("x", "<f4"), ("y", "<f4"), ("t", "<i8")]))
    with pytest.raises(PointCloud2Error, match="structured"):
        array_to_pointcloud2(np.zeros((2, 3)))


# ---------------------------------------------------------------------------------------------
# Fuzz: a slow, obviously-right reference decoder (struct.unpack_from per value) decides what a
# message means; the real decoder must agree, or raise PointCloud2Error exactly when it is invalid.
# ---------------------------------------------------------------------------------------------
_STRUCT = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}
NAMES = ["x", "y", "z", "rcs", "intensity", "v_r", "doppler", "ring", ""]


def _reference(msg: SimpleNamespace, feature_names: tuple[str, ...]) -> tuple | None:
    """(points, features) the message encodes, or None if it is invalid."""
    ints = [msg.height, msg.width, msg.point_step, msg.row_step]
    if any(not isinstance(v, int) or v < 0 for v in ints) or not msg.fields:
        return None
    seen: dict[str, tuple[int, int, int]] = {}
    for f in msg.fields:
        if not f.name or f.name in seen or f.datatype not in _STRUCT or f.count < 1 or f.offset < 0:
            return None
        if f.offset + struct.calcsize(_STRUCT[f.datatype]) * f.count > msg.point_step:
            return None
        seen[f.name] = (f.offset, f.datatype, f.count)
    if "x" not in seen or "y" not in seen or any(seen[c][2] != 1 for c in "xyz" if c in seen):
        return None
    n = msg.width * msg.height
    if (
        n == 0
        or msg.row_step < msg.point_step * msg.width
        or len(msg.data) < msg.row_step * msg.height
    ):
        return None
    alias = {"rcs": ["rcs", "intensity"], "v_r": ["v_r", "doppler"]}
    used = []
    for name in feature_names:
        field = next((a for a in alias.get(name, [name]) if a in seen), None)
        if field is None:
            return None
        used.append(field)
    e = ">" if msg.is_bigendian else "<"
    pts, feats = [], []
    for r in range(msg.height):
        for c in range(msg.width):
            base = r * msg.row_step + c * msg.point_step

            def val(field: str, k: int = 0, base: int = base) -> float:
                off, dt, _ = seen[field]
                fmt = e + _STRUCT[dt]
                return struct.unpack_from(fmt, msg.data, base + off + k * struct.calcsize(fmt))[0]

            p = [float(val(cc)) if cc in seen else 0.0 for cc in "xyz"]
            with np.errstate(over="ignore"):
                fv = [float(np.float32(val(f, k))) for f in used for k in range(seen[f][2])]
            if all(math.isfinite(v) for v in p + fv):
                pts.append(p)
                feats.append(fv)
    return (
        (np.array(pts).reshape(-1, 3), np.array(feats, np.float32).reshape(len(pts), -1))
        if pts
        else None
    )


@st.composite
def messages(draw: st.DrawFn) -> SimpleNamespace:
    """A valid random layout, then (mostly) one targeted corruption, or a wholly random one."""
    mutation = draw(
        st.sampled_from(
            [
                "none",
                "none",
                "none",
                "short_data",
                "row_step",
                "past_end",
                "datatype",
                "count",
                "drop_field",
                "empty",
                "random",
            ]
        )
    )
    fields, offset = [], 0
    names = ["x", "y"] + draw(st.lists(st.sampled_from(NAMES[2:]), max_size=3, unique=True))
    for name in draw(st.permutations(names)):
        dt = draw(st.integers(1, 8))
        count = 1 if name in "xyz" else draw(st.integers(1, 2))
        offset += draw(st.integers(0, 3))
        fields.append(SimpleNamespace(name=name, offset=offset, datatype=dt, count=count))
        offset += struct.calcsize(_STRUCT[dt]) * count
    point_step = offset + draw(st.integers(0, 4))
    width, height = draw(st.integers(1, 5)), draw(st.integers(1, 3))
    row_step = point_step * width + draw(st.integers(0, 6))
    size = row_step * height + draw(st.integers(0, 3))
    victim = draw(st.sampled_from(fields))
    if mutation == "random":
        fields = [
            SimpleNamespace(
                name=draw(st.sampled_from(NAMES)),
                offset=draw(st.integers(-2, 40)),
                datatype=draw(st.integers(-1, 10)),
                count=draw(st.integers(-1, 3)),
            )
            for _ in range(draw(st.integers(0, 5)))
        ]
        point_step, width, height = (
            draw(st.integers(-1, 48)),
            draw(st.integers(0, 5)),
            draw(st.integers(0, 3)),
        )
        row_step = max(point_step, 0) * width + draw(st.integers(-3, 6))
        size = draw(st.integers(0, max(row_step, 0) * height + 5))
    elif mutation == "short_data":
        size = row_step * height - draw(st.integers(1, row_step * height))
    elif mutation == "row_step":
        row_step = point_step * width - draw(st.integers(1, point_step * width))
    elif mutation == "past_end":
        victim.offset = point_step - draw(st.integers(0, 1))
    elif mutation == "datatype":
        victim.datatype = draw(st.sampled_from([-1, 0, 9, 255]))
    elif mutation == "count":
        victim.count = draw(st.sampled_from([0, -1] + ([2] if victim.name in "xyz" else [])))
    elif mutation == "drop_field":
        fields = [f for f in fields if f is not victim]
    elif mutation == "empty":
        width, height = draw(st.sampled_from([(0, 1), (3, 0), (0, 0)]))
    data = draw(st.binary(min_size=max(size, 0), max_size=max(size, 0)))
    container = draw(st.sampled_from(["bytes", "numpy", "array"]))
    if container == "numpy":
        data_obj: object = np.frombuffer(data, np.uint8)
    elif container == "array":
        import array

        data_obj = array.array("B", data)
    else:
        data_obj = data
    msg = SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=3, nanosec=4), frame_id="radar"),
        height=height,
        width=width,
        point_step=point_step,
        row_step=row_step,
        fields=fields,
        is_bigendian=draw(st.booleans()),
        data=data_obj,
        is_dense=draw(st.booleans()),
    )
    msg.raw = data
    return msg


@settings(max_examples=FUZZ_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(msg=messages(), feats=st.sampled_from([(), ("rcs",), ("rcs", "v_r"), ("ring",)]))
def test_fuzz_decoder_only_raises_pointcloud2error_and_never_lies(
    msg: SimpleNamespace, feats: tuple[str, ...]
) -> None:
    ref_msg = SimpleNamespace(**{**vars(msg), "data": msg.raw})
    expected = _reference(ref_msg, feats)
    try:
        scan = pointcloud2_to_scan(msg, feats)
    except PointCloud2Error:
        assert expected is None, "decoder rejected a valid message"
        return
    assert expected is not None, "decoder accepted an invalid message"
    pts, fts = expected
    np.testing.assert_array_equal(scan.points, pts)
    np.testing.assert_array_equal(scan.features, fts)
    assert scan.stamp_ns == 3_000_000_004 and scan.frame_id == "radar"
