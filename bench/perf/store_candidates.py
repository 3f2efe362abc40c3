"""The store formats ``bench.perf.store_formats`` compares: the synthetic fleet, and for each
candidate its writer (one drive into a folder) and its reader (a scan by drive and index)."""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

CANDIDATES = ("npy_pread", "npy_mmap", "parquet", "arrow_ipc", "arrow_ipc_mmap", "zarr")
PACKAGE = {n: "pyarrow" for n in ("parquet", "arrow_ipc", "arrow_ipc_mmap")} | {"zarr": "zarr"}


# ---------------------------------------------------------------------------------------------
# The synthetic fleet


@dataclass
class Drive:
    points: np.ndarray  # (N, 3) float32
    features: np.ndarray  # (N, 2) float32
    offsets: np.ndarray  # (n + 1,) int64
    stamps: np.ndarray  # (n,) int64
    coarse: np.ndarray  # (n, 4, 4) float64
    gt: np.ndarray  # (n, 4, 4) float64

    @property
    def n(self) -> int:
        return len(self.stamps)


def _poses(x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    T = np.zeros((len(x), 4, 4))
    c, s = np.cos(yaw), np.sin(yaw)
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 2, 2] = T[:, 3, 3] = 1.0
    T[:, 0, 3], T[:, 1, 3] = x, y
    return T


def make_drive(d: int, n: int, lo: int, hi: int, seed: int) -> Drive:
    rng = np.random.default_rng([seed, d])
    sizes = rng.integers(lo, hi + 1, n)
    offsets = np.r_[0, np.cumsum(sizes)].astype(np.int64)
    m = int(offsets[-1])
    points = np.c_[
        rng.uniform(0, 150, (m, 1)), rng.uniform(-75, 75, (m, 1)), rng.normal(0, 0.5, (m, 1))
    ].astype(np.float32)
    features = np.c_[rng.normal(5, 8, (m, 1)), rng.normal(0, 4, (m, 1))].astype(np.float32)
    t = np.arange(n) / 13.0
    stamps = (1_700_000_000 * 10**9 + d * 10**12 + (t * 1e9)).astype(np.int64)
    gt = _poses(10 * t, np.sin(t / 7), 0.02 * t)
    coarse = _poses(10 * t + rng.normal(0, 1.5, n), np.sin(t / 7) + rng.normal(0, 1.5, n), 0.02 * t)
    return Drive(points, features, offsets, stamps, coarse, gt)


# ---------------------------------------------------------------------------------------------
# Writers (one drive into one folder) and readers (a store of drive folders)

Scan = tuple[np.ndarray, np.ndarray, int, np.ndarray, np.ndarray]


class Reader:
    """A store's drives, opened: ``counts[d]`` scans in drive ``d``; ``read(d, i)`` is scan ``i``
    as (points (n, 3) f32, features (n, 2) f32, stamp, coarse (4, 4), gt (4, 4))."""

    counts: list[int]

    def read(self, d: int, i: int) -> Scan:
        raise NotImplementedError

    def close(self) -> None:
        pass


def write_npy(drive: Drive, out: Path) -> None:
    for name in ("points", "features", "offsets", "stamps", "coarse", "gt"):
        np.save(out / f"{name}.npy", getattr(drive, name))


def npy_layout(path: Path) -> tuple[int, tuple[int, ...], np.dtype]:
    """(byte offset of the data, shape, dtype) of a C-ordered .npy file, from its header."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ValueError(f"{path}: .npy version {version} not read here")
        if fortran or dtype.hasobject:
            raise ValueError(f"{path}: not a C-ordered plain array")
        return f.tell(), shape, dtype


def _pread_into(fd: int, out: np.ndarray, offset: int) -> None:
    view = memoryview(out.reshape(-1).view(np.uint8))
    done = 0
    while done < len(view):
        got = os.preadv(fd, [view[done:]], offset + done)
        if got <= 0:
            raise OSError(f"short read at {offset + done}")
        done += got


class NpyPreadReader(Reader):
    """The project's store: the small arrays loaded, points / features read with preadv."""

    def __init__(self, root: Path) -> None:
        self.drives: list[dict[str, Any]] = []
        for folder in sorted(p for p in root.iterdir() if p.is_dir()):
            d: dict[str, Any] = {k: np.load(folder / f"{k}.npy") for k in _META}
            for name in ("points", "features"):
                off, shape, dtype = npy_layout(folder / f"{name}.npy")
                d[name] = (os.open(folder / f"{name}.npy", os.O_RDONLY), off, shape[1], dtype)
            self.drives.append(d)
        self.counts = [len(d["stamps"]) for d in self.drives]

    def read(self, d: int, i: int) -> Scan:
        dr = self.drives[d]
        a, b = int(dr["offsets"][i]), int(dr["offsets"][i + 1])
        arrays = []
        for name in ("points", "features"):
            fd, off, width, dtype = dr[name]
            arr = np.empty((b - a, width), dtype)
            _pread_into(fd, arr, off + a * width * dtype.itemsize)
            arrays.append(arr)
        return arrays[0], arrays[1], int(dr["stamps"][i]), dr["coarse"][i], dr["gt"][i]

    def close(self) -> None:
        for dr in self.drives:
            os.close(dr["points"][0])
            os.close(dr["features"][0])


_META = ("offsets", "stamps", "coarse", "gt")


class _FlatReader(Reader):
    """Drives as dicts of flat arrays (``points`` / ``features`` by point, ``_META`` by scan); a
    scan is its offsets' slice, copied out where ``copy`` (a memory map's pages stay mapped)."""

    drives: list[dict[str, Any]]
    copy = False

    def read(self, d: int, i: int) -> Scan:
        dr = self.drives[d]
        a, b = int(dr["offsets"][i]), int(dr["offsets"][i + 1])
        pts, feats = dr["points"][a:b], dr["features"][a:b]
        if self.copy:
            pts, feats = np.array(pts), np.array(feats)
        return pts, feats, int(dr["stamps"][i]), dr["coarse"][i], dr["gt"][i]


class NpyMmapReader(_FlatReader):
    copy = True

    def __init__(self, root: Path) -> None:
        self.drives = []
        for folder in sorted(p for p in root.iterdir() if p.is_dir()):
            d = {k: np.load(folder / f"{k}.npy") for k in _META}
            for name in ("points", "features"):
                d[name] = np.load(folder / f"{name}.npy", mmap_mode="r")
            self.drives.append(d)
        self.counts = [len(d["stamps"]) for d in self.drives]


def _list_array(flat: np.ndarray, offsets: np.ndarray, width: int) -> Any:
    import pyarrow as pa

    return pa.ListArray.from_arrays(
        pa.array((offsets * width).astype(np.int32)), pa.array(flat.reshape(-1))
    )


def _pose_array(T: np.ndarray) -> Any:
    import pyarrow as pa

    return pa.FixedSizeListArray.from_arrays(pa.array(T.reshape(-1)), 16)


def write_parquet(drive: Drive, out: Path, rows_per_group: int) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table(
        {
            "points": _list_array(drive.points, drive.offsets, 3),
            "features": _list_array(drive.features, drive.offsets, 2),
            "stamp": pa.array(drive.stamps),
            "coarse": _pose_array(drive.coarse),
            "gt": _pose_array(drive.gt),
        }
    )
    # No dictionary: on float coordinates it only adds a dictionary page (~40 % larger files).
    pq.write_table(
        table, out / "scans.parquet", row_group_size=rows_per_group, use_dictionary=False
    )


class ParquetReader(Reader):
    """One row group read (and decoded) per scan; the stamps and poses read at open."""

    def __init__(self, root: Path) -> None:
        import pyarrow.parquet as pq

        self.files, self.meta = [], []
        for folder in sorted(p for p in root.iterdir() if p.is_dir()):
            pf = pq.ParquetFile(folder / "scans.parquet")
            t = pf.read(columns=["stamp", "coarse", "gt"])
            self.meta.append(
                (
                    t["stamp"].to_numpy(),
                    np.asarray(t["coarse"].combine_chunks().values).reshape(-1, 4, 4),
                    np.asarray(t["gt"].combine_chunks().values).reshape(-1, 4, 4),
                )
            )
            self.files.append((pf, pf.metadata.row_group(0).num_rows))
        self.counts = [len(m[0]) for m in self.meta]

    def read(self, d: int, i: int) -> Scan:
        pf, g = self.files[d]
        t = pf.read_row_group(i // g, columns=["points", "features"])
        r = i % g
        out = []
        for name, width in (("points", 3), ("features", 2)):
            col = t[name].combine_chunks()
            offs = col.offsets.to_numpy()
            vals = col.values.to_numpy()
            out.append(vals[offs[r] : offs[r + 1]].reshape(-1, width))
        stamps, coarse, gt = self.meta[d]
        return out[0], out[1], int(stamps[i]), coarse[i], gt[i]


def write_arrow_ipc(drive: Drive, out: Path) -> None:
    import pyarrow as pa

    schema = pa.schema(
        [("points", pa.list_(pa.float32(), 3)), ("features", pa.list_(pa.float32(), 2))]
    )
    with pa.OSFile(str(out / "scans.arrow"), "wb") as sink:
        with pa.ipc.new_file(sink, schema) as writer:
            for i in range(drive.n):
                a, b = drive.offsets[i], drive.offsets[i + 1]
                writer.write_batch(
                    pa.record_batch(
                        [
                            pa.FixedSizeListArray.from_arrays(drive.points[a:b].reshape(-1), 3),
                            pa.FixedSizeListArray.from_arrays(drive.features[a:b].reshape(-1), 2),
                        ],
                        schema=schema,
                    )
                )
    meta = pa.table(
        {"stamp": drive.stamps, "coarse": _pose_array(drive.coarse), "gt": _pose_array(drive.gt)}
    )
    with pa.OSFile(str(out / "meta.arrow"), "wb") as sink:
        with pa.ipc.new_file(sink, meta.schema) as writer:
            writer.write_table(meta)


class ArrowIpcReader(Reader):
    """One record batch per scan, read by its footer's block offset (``get_batch``)."""

    def __init__(self, root: Path, mmap: bool) -> None:
        import pyarrow as pa

        self.files, self.meta = [], []
        for folder in sorted(p for p in root.iterdir() if p.is_dir()):
            t = pa.ipc.open_file(pa.OSFile(str(folder / "meta.arrow"))).read_all()
            self.meta.append(
                (
                    t["stamp"].to_numpy(),
                    np.asarray(t["coarse"].combine_chunks().values).reshape(-1, 4, 4),
                    np.asarray(t["gt"].combine_chunks().values).reshape(-1, 4, 4),
                )
            )
            path = str(folder / "scans.arrow")
            self.files.append(pa.ipc.open_file(pa.memory_map(path) if mmap else pa.OSFile(path)))
        self.mmap = mmap
        self.counts = [len(m[0]) for m in self.meta]

    def read(self, d: int, i: int) -> Scan:
        batch = self.files[d].get_batch(i)
        pts = batch.column(0).values.to_numpy().reshape(-1, 3)
        feats = batch.column(1).values.to_numpy().reshape(-1, 2)
        if self.mmap:  # copy out of the map, as npy_mmap does (the pages are touched here)
            pts, feats = pts.copy(), feats.copy()
        stamps, coarse, gt = self.meta[d]
        return pts, feats, int(stamps[i]), coarse[i], gt[i]


def _zarr_save(path: Path, data: np.ndarray, chunks: tuple[int, ...]) -> None:
    import zarr

    if hasattr(zarr, "create_array"):  # zarr 3
        arr = zarr.create_array(
            store=str(path), shape=data.shape, chunks=chunks, dtype=data.dtype, overwrite=True
        )
    else:  # zarr 2
        arr = zarr.open_array(
            str(path), mode="w", shape=data.shape, chunks=chunks, dtype=data.dtype
        )
    arr[...] = data


def write_zarr(drive: Drive, out: Path, chunk: int) -> None:
    root = out / "drive.zarr"
    for name in ("points", "features"):
        data = getattr(drive, name)
        _zarr_save(root / name, data, (chunk, data.shape[1]))
    for name in _META:
        data = getattr(drive, name)
        _zarr_save(root / name, data, data.shape)


class ZarrReader(_FlatReader):
    def __init__(self, root: Path) -> None:
        import zarr

        self.drives = []
        for folder in sorted(p for p in root.iterdir() if p.is_dir()):
            z = folder / "drive.zarr"
            d: dict[str, Any] = {k: zarr.open_array(str(z / k), mode="r")[...] for k in _META}
            for name in ("points", "features"):
                d[name] = zarr.open_array(str(z / name), mode="r")
            self.drives.append(d)
        self.counts = [len(d["stamps"]) for d in self.drives]


def writer_for(name: str, args: argparse.Namespace) -> Callable[[Drive, Path], None]:
    return {
        "npy_pread": write_npy,
        "npy_mmap": write_npy,
        "parquet": lambda dr, out: write_parquet(dr, out, args.parquet_group),
        "arrow_ipc": write_arrow_ipc,
        "arrow_ipc_mmap": write_arrow_ipc,
        "zarr": lambda dr, out: write_zarr(dr, out, args.zarr_chunk),
    }[name]


def open_reader(name: str, root: Path) -> Reader:
    if name == "npy_pread":
        return NpyPreadReader(root)
    if name == "npy_mmap":
        return NpyMmapReader(root)
    if name == "parquet":
        return ParquetReader(root)
    if name in ("arrow_ipc", "arrow_ipc_mmap"):
        return ArrowIpcReader(root, mmap=name == "arrow_ipc_mmap")
    if name == "zarr":
        return ZarrReader(root)
    raise ValueError(name)


# ---------------------------------------------------------------------------------------------
# Measuring
