"""PCD and PLY cloud files: their fields read into arrays by name, and float32 clouds written.

Readers return {field: (N, count) array} and leave features and aliases to ``files.load_cloud``;
a file they cannot read is an error naming it and what is wrong.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from direg_core.errors import DiregInputError

# -- PCD ------------------------------------------------------------------------------------
_PCD_TYPES = {
    ("F", 4): "f4",
    ("F", 8): "f8",
    ("I", 1): "i1",
    ("I", 2): "i2",
    ("I", 4): "i4",
    ("I", 8): "i8",
    ("U", 1): "u1",
    ("U", 2): "u2",
    ("U", 4): "u4",
    ("U", 8): "u8",
}


def read_pcd(path: str | Path) -> dict[str, np.ndarray]:
    """Fields of a PCD v0.5-0.7 file (``DATA ascii | binary | binary_compressed``) as
    {name: (N, count) array}; '_' padding fields are skipped."""
    p = Path(path)
    raw = p.read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise DiregInputError(f"{p.name}: PCD header has no DATA line")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        names = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = [t.upper() for t in header["TYPE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
        n = int(header.get("POINTS", [0])[0]) or int(header["WIDTH"][0]) * int(
            header.get("HEIGHT", ["1"])[0]
        )
        mode = header["DATA"][0].lower()
    except (KeyError, ValueError, IndexError) as e:
        raise DiregInputError(
            f"{p.name}: malformed PCD header ({e}); expected FIELDS, SIZE, "
            f"TYPE, [COUNT], WIDTH, [HEIGHT], POINTS, DATA"
        ) from None
    if not len(names) == len(sizes) == len(types) == len(counts):
        raise DiregInputError(f"{p.name}: FIELDS, SIZE, TYPE and COUNT have different lengths")
    fmts = []
    for name, s, t in zip(names, sizes, types):
        if (t, s) not in _PCD_TYPES:
            raise DiregInputError(f"{p.name}: field '{name}' has unsupported TYPE {t} SIZE {s}")
        fmts.append(np.dtype("<" + _PCD_TYPES[(t, s)]))
    if mode == "ascii":
        text = raw[pos:].decode("ascii", errors="replace").split()
        width = sum(counts)
        if len(text) < n * width:
            raise DiregInputError(
                f"{p.name}: {len(text)} values in DATA ascii, expected {n} points x {width}"
            )
        table = np.array(text[: n * width], dtype=np.float64).reshape(n, width)
        out, col = {}, 0
        for name, fmt, c in zip(names, fmts, counts):
            if name != "_":
                out[name] = table[:, col : col + c].astype(fmt)
            col += c
        return out
    if mode == "binary":
        dtype = np.dtype([(f"f{k}", fmt, (c,)) for k, (fmt, c) in enumerate(zip(fmts, counts))])
        if len(raw) - pos < n * dtype.itemsize:
            raise DiregInputError(
                f"{p.name}: DATA binary holds {len(raw) - pos} bytes, expected "
                f"{n} points x {dtype.itemsize} bytes"
            )
        arr = np.frombuffer(raw, dtype, count=n, offset=pos)
        return {name: arr[f"f{k}"].reshape(n, -1) for k, name in enumerate(names) if name != "_"}
    if mode == "binary_compressed":
        if len(raw) - pos < 8:
            raise DiregInputError(f"{p.name}: DATA binary_compressed has no size words")
        csize, usize = np.frombuffer(raw, "<u4", count=2, offset=pos)
        data = lzf_decompress(raw[pos + 8 : pos + 8 + int(csize)], int(usize))
        out, off = {}, 0
        for name, fmt, c in zip(names, fmts, counts):  # column-major: one block per field
            nbytes = n * c * fmt.itemsize
            if off + nbytes > len(data):
                raise DiregInputError(f"{p.name}: compressed data too short for field '{name}'")
            if name != "_":
                out[name] = np.frombuffer(data, fmt, count=n * c, offset=off).reshape(n, c)
            off += nbytes
        return out
    raise DiregInputError(
        f"{p.name}: unknown PCD DATA mode '{mode}' (ascii, binary, binary_compressed)"
    )


def lzf_decompress(src: bytes, size: int) -> bytes:
    """LZF (liblzf) decompression, as PCL's binary_compressed uses; pure Python."""
    out = bytearray()
    i, n = 0, len(src)
    try:
        while i < n:
            ctrl = src[i]
            i += 1
            if ctrl < 32:  # literal run of ctrl + 1 bytes
                out += src[i : i + ctrl + 1]
                i += ctrl + 1
            else:  # back reference: length (3 bits, extended), distance (13 bits)
                length = ctrl >> 5
                if length == 7:
                    length += src[i]
                    i += 1
                ref = len(out) - ((ctrl & 0x1F) << 8) - src[i] - 1
                i += 1
                if ref < 0:
                    raise IndexError("reference before start")
                for k in range(length + 2):  # may overlap itself: byte by byte
                    out.append(out[ref + k])
    except IndexError:
        raise DiregInputError("corrupt LZF data in PCD binary_compressed") from None
    if len(out) != size:
        raise DiregInputError(f"LZF data decompressed to {len(out)} bytes, expected {size}")
    return bytes(out)


# -- PLY ------------------------------------------------------------------------------------
_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Scalar properties of a PLY file's ``vertex`` element as {name: (N, 1) array}.

    ascii and binary (little / big endian); elements before ``vertex`` must have scalar
    properties only in binary files (their size is fixed then), as in clouds written by
    Open3D, PCL and CloudCompare.
    """
    p = Path(path)
    raw = p.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise DiregInputError(f"{p.name} is not a PLY file (no 'ply' ... 'end_header')")
    body = raw.find(b"\n", end) + 1
    fmt = ""
    elements: list[tuple[str, int, list[tuple[str, str | None]]]] = []
    for line in raw[:end].decode("ascii", errors="replace").splitlines()[1:]:
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property" and elements:
            if parts[1] == "list":
                elements[-1][2].append((parts[-1], None))
            elif parts[1] in _PLY_TYPES:
                elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]]))
            else:
                raise DiregInputError(f"{p.name}: unknown PLY property type '{parts[1]}'")
    order = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": "="}.get(fmt)
    if order is None:
        raise DiregInputError(f"{p.name}: unsupported PLY format '{fmt}'")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise DiregInputError(f"{p.name}: PLY has no 'vertex' element (elements: {names})")
    offset, line_skip = body, 0
    for name, count, props in elements:
        lists = [pn for pn, t in props if t is None]
        if name == "vertex":
            if lists:
                raise DiregInputError(f"{p.name}: vertex list properties {lists} are not supported")
            if order == "=":
                lines = raw[body:].decode("ascii", errors="replace").splitlines()
                rows = [ln.split() for ln in lines[line_skip : line_skip + count]]
                try:
                    vals = np.array(rows, dtype=np.float64).reshape(count, len(props))
                except ValueError:
                    raise DiregInputError(
                        f"{p.name}: vertex rows do not hold {len(props)} numbers each"
                    ) from None
                return {pn: vals[:, k : k + 1].astype(str(t)) for k, (pn, t) in enumerate(props)}
            dtype = np.dtype([(pn, order + str(t)) for pn, t in props])
            if len(raw) - offset < count * dtype.itemsize:
                raise DiregInputError(
                    f"{p.name}: vertex data truncated ({len(raw) - offset} "
                    f"bytes, expected {count * dtype.itemsize})"
                )
            arr = np.frombuffer(raw, dtype, count=count, offset=offset)
            return {
                pn: arr[pn].astype(arr[pn].dtype.newbyteorder("=")).reshape(-1, 1)
                for pn, _ in props
            }
        # An element stored before the vertices: skip its lines (ascii) or bytes (binary, which
        # needs a fixed size, i.e. no list properties).
        if lists and order != "=":
            raise DiregInputError(
                f"{p.name}: element '{name}' with list properties precedes the "
                f"vertices in a binary PLY; not supported"
            )
        line_skip += count
        if order != "=":
            offset += count * np.dtype([(pn, "<" + str(t)) for pn, t in props]).itemsize
    raise AssertionError("unreachable")


def _body(data: np.ndarray, binary: bool) -> bytes:
    if binary:
        return data.tobytes()
    return "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in data).encode()


def write_pcd(names: Sequence[str], data: np.ndarray, *, binary: bool = True) -> bytes:
    """A PCD v0.7 file of (N, len(names)) little-endian float32 ``data``."""
    k = len(names)
    head = (
        f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {' '.join(names)}\n"
        f"SIZE {' '.join(['4'] * k)}\nTYPE {' '.join(['F'] * k)}\nCOUNT {' '.join(['1'] * k)}\n"
        f"WIDTH {len(data)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(data)}\n"
        f"DATA {'binary' if binary else 'ascii'}\n"
    )
    return head.encode() + _body(data, binary)


def write_ply(names: Sequence[str], data: np.ndarray, *, binary: bool = True) -> bytes:
    """A PLY file whose ``vertex`` element has the float ``names`` of (N, len(names)) ``data``."""
    fmt = "binary_little_endian" if binary else "ascii"
    head = (
        f"ply\nformat {fmt} 1.0\nelement vertex {len(data)}\n"
        + "".join(f"property float {n}\n" for n in names)
        + "end_header\n"
    )
    return head.encode() + _body(data, binary)
