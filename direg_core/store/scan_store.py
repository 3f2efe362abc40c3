"""A scan store on disk: one folder of ``.npy`` files per drive, read a scan at a time.

Layout (``FORMAT`` 1)::

    STORE/store.json                      format version
    STORE/drives/<drive>/drive.json       name, source recording and its fingerprint, feature
                                          names, frames, counts, the recording's read report
    STORE/drives/<drive>/points.npy       (P, 3) float32: every scan's points, one after another
    STORE/drives/<drive>/features.npy     (P, C) float32
    STORE/drives/<drive>/offsets.npy      (n + 1,) int64: scan i is rows offsets[i]:offsets[i+1]
    STORE/drives/<drive>/stamps.npy       (n,) int64 ns
    STORE/drives/<drive>/frames.npy       (n,) int32 index into drive.json's frames
    STORE/drives/<drive>/coarse.npy, gt.npy  (n, 4, 4) float64 T_map_from_sensor, NaN where none
    STORE/pairs/<split>.npy, mining.json  mined pairs (``store.pairs``)
    STORE/report.json                     the last ``direg index`` run's per-recording report

A drive is written into ``drives/.partial-*`` and renamed into place when complete, so a store
holds only whole drives whatever stopped the writer (Ctrl-C, SIGKILL, a full disk); leftovers are
removed by the next writer. Reads use ``os.pread`` at offsets from the ``.npy`` headers instead of
memory maps: a training process reading every scan of a fleet keeps none of it resident, so its
memory does not grow with the store (``docs/STORE.md`` has the measurements behind the format).
Points are stored as float32, the type radar drivers publish (lossless for them).
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from direg_core.cloud import Scan
from direg_core.errors import DiregInputError
from direg_core.io.mining import ScanTable, table_from_poses

FORMAT = 1
STORE_FILE = "store.json"
DRIVE_FILE = "drive.json"
REPORT_FILE = "report.json"
PARTIAL = ".partial-"


class StoreError(DiregInputError):
    """A store that is missing, of another format, or damaged (names the path)."""


def is_store(path: str | Path) -> bool:
    """Whether ``path`` is a scan store's folder (it holds ``store.json``)."""
    return (Path(path) / STORE_FILE).is_file()


def write_json(path: Path, obj: Any) -> None:
    """Write JSON atomically (temporary file, then rename): readers never see half a file."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str))
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# .npy files: streamed writes, positioned reads
# ---------------------------------------------------------------------------------------------
_HEADER_LEN = 128  # bytes reserved for the header (magic + length + dict), multiple of 64


class NpyAppender:
    """Rows appended to a ``.npy`` file whose length is not known up front (streaming: a drive
    of any length is written with one scan in memory). ``close()`` writes the final header."""

    def __init__(self, path: Path, dtype: str, row_shape: tuple[int, ...]) -> None:
        self.path, self.dtype, self.row_shape, self.rows = path, np.dtype(dtype), row_shape, 0
        self.f = open(path, "wb")
        self.f.write(b"\0" * _HEADER_LEN)

    def append(self, rows: np.ndarray) -> None:
        a = np.ascontiguousarray(rows, self.dtype).reshape((-1, *self.row_shape))
        self.f.write(a.tobytes())
        self.rows += len(a)

    def close(self) -> None:
        shape = (self.rows, *self.row_shape)
        d = f"{{'descr': '{self.dtype.str}', 'fortran_order': False, 'shape': {shape}, }}"
        body = d.encode("latin1").ljust(_HEADER_LEN - 10 - 1) + b"\n"
        self.f.seek(0)
        self.f.write(b"\x93NUMPY\x01\x00" + len(body).to_bytes(2, "little") + body)
        self.f.close()


@dataclass(frozen=True)
class NpyRows:
    """Positioned reads of rows of a ``.npy`` file (nothing mapped, nothing kept open)."""

    path: Path
    offset: int
    dtype: np.dtype
    shape: tuple[int, ...]

    @staticmethod
    def open(path: Path) -> NpyRows:
        try:
            with open(path, "rb") as f:
                version = np.lib.format.read_magic(f)
                read = (
                    np.lib.format.read_array_header_1_0
                    if version == (1, 0)
                    else np.lib.format.read_array_header_2_0
                )
                shape, fortran, dtype = read(f)
                offset = f.tell()
        except (OSError, ValueError) as e:
            raise StoreError(f"cannot read {path}: {e}") from None
        if fortran:
            raise StoreError(f"{path}: Fortran-ordered arrays are not a store's")
        return NpyRows(path, offset, np.dtype(dtype), tuple(shape))

    def __len__(self) -> int:
        return self.shape[0]

    def read(self, start: int, stop: int) -> np.ndarray:
        row = self.dtype.itemsize * int(np.prod(self.shape[1:], dtype=np.int64))
        n = max(0, stop - start)
        fd = os.open(self.path, os.O_RDONLY)
        try:
            buf = os.pread(fd, n * row, self.offset + start * row)
        finally:
            os.close(fd)
        if len(buf) != n * row:
            raise StoreError(f"{self.path}: rows {start}:{stop} lie past the end of the file")
        return np.frombuffer(buf, self.dtype).reshape((n, *self.shape[1:]))

    def all(self) -> np.ndarray:
        return self.read(0, len(self))


# ---------------------------------------------------------------------------------------------
# Drives
# ---------------------------------------------------------------------------------------------
class DriveWriter:
    """Streams the scans of one drive into a ``.partial-*`` folder; ``commit`` moves it into the
    store whole, ``abort`` removes it."""

    def __init__(self, root: Path, name: str, feature_names: tuple[str, ...] | None = None):
        self.root, self.name = root, name
        self.dir = root / "drives" / f"{PARTIAL}{name}-{uuid.uuid4().hex[:8]}"
        self.dir.mkdir(parents=True)
        self.feature_names = feature_names
        self.frames: list[str] = []
        self.n = 0
        self._files: dict[str, NpyAppender] = {}
        self._offset = 0

    def _file(self, key: str, dtype: str, row: tuple[int, ...]) -> NpyAppender:
        f = self._files.get(key)
        if f is None:
            f = self._files[key] = NpyAppender(self.dir / f"{key}.npy", dtype, row)
            if key == "offsets":
                f.append(np.zeros(1, np.int64))
        return f

    def add(self, scan: Scan) -> None:
        if self.feature_names is None:
            self.feature_names = tuple(scan.feature_names)
        if tuple(scan.feature_names) != self.feature_names:
            raise StoreError(
                f"drive {self.name}: scan {scan.index} has features {scan.feature_names}, "
                f"earlier scans {self.feature_names}"
            )
        if scan.frame_id not in self.frames:
            self.frames.append(scan.frame_id)
        nan = np.full((4, 4), np.nan)
        self._file("points", "<f4", (3,)).append(scan.points)
        self._file("features", "<f4", (len(self.feature_names),)).append(scan.features)
        self._offset += len(scan)
        self._file("offsets", "<i8", ()).append(np.array([self._offset]))
        self._file("stamps", "<i8", ()).append(np.array([scan.stamp_ns]))
        self._file("frames", "<i4", ()).append(np.array([self.frames.index(scan.frame_id)]))
        for key, T in (
            ("coarse", scan.T_map_from_sensor_coarse),
            ("gt", scan.T_map_from_sensor_gt),
        ):
            self._file(key, "<f8", (4, 4)).append(nan if T is None else T)
        self.n += 1

    def commit(self, meta: dict[str, Any]) -> Path:
        """Close the files, write ``drive.json`` and rename the drive into the store (replacing an
        older copy of the same drive)."""
        for f in self._files.values():
            f.close()
        info = {
            **meta,
            "name": self.name,
            "scans": self.n,
            "points": self._offset,
            "feature_names": list(self.feature_names or ()),
            "frames": self.frames,
        }
        write_json(self.dir / DRIVE_FILE, info)
        final = self.root / "drives" / self.name
        old = None
        if final.exists():
            old = final.with_name(f"{PARTIAL}old-{self.name}-{uuid.uuid4().hex[:8]}")
            os.replace(final, old)
        os.replace(self.dir, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return final

    def abort(self) -> None:
        for f in self._files.values():
            f.f.close()
        shutil.rmtree(self.dir, ignore_errors=True)


@dataclass(frozen=True)
class DriveInfo:
    name: str
    path: Path
    scans: int
    feature_names: tuple[str, ...]
    frames: tuple[str, ...]
    meta: dict[str, Any]


@lru_cache(maxsize=4096)  # a few headers per drive; bounded, so a fleet's store cannot fill it
def _rows(path: Path) -> NpyRows:
    return NpyRows.open(path)


class ScanStore:
    """The scans of a store's complete drives, addressed by a global id (drives sorted by name,
    then scan index). Holds O(drives) in memory; every scan is read from disk when asked for.
    Pickles as its path (worker processes reopen it)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not is_store(self.root):
            raise StoreError(
                f"{self.root} is not a scan store (no {STORE_FILE}); make one with "
                "`direg index RECORDINGS... --out STORE`"
            )
        fmt = json.loads((self.root / STORE_FILE).read_text()).get("format")
        if fmt != FORMAT:
            raise StoreError(f"{self.root}: store format {fmt}, this direg reads {FORMAT}")
        self.drives: list[DriveInfo] = []
        for d in sorted((self.root / "drives").glob(f"*/{DRIVE_FILE}")):
            if d.parent.name.startswith(PARTIAL):
                continue
            info = json.loads(d.read_text())
            self.drives.append(
                DriveInfo(
                    info["name"],
                    d.parent,
                    int(info["scans"]),
                    tuple(info["feature_names"]),
                    tuple(info["frames"]),
                    info,
                )
            )
        self.first = np.concatenate([[0], np.cumsum([d.scans for d in self.drives])]).astype(
            np.int64
        )

    @staticmethod
    def create(root: str | Path) -> ScanStore:
        """Open the store at ``root``, making an empty one if there is none."""
        root = Path(root)
        if root.exists() and not is_store(root) and any(root.iterdir()):
            raise StoreError(f"{root} exists and is not a scan store; give an empty or new folder")
        (root / "drives").mkdir(parents=True, exist_ok=True)
        if not is_store(root):
            write_json(root / STORE_FILE, {"format": FORMAT, "generator": "direg index"})
        return ScanStore(root)

    def __reduce__(self) -> tuple[Any, ...]:
        return (ScanStore, (self.root,))

    def __len__(self) -> int:
        return int(self.first[-1])

    def drive_key(self) -> list[list[Any]]:
        """What mined pairs depend on: the drives and their sizes."""
        return [[d.name, d.scans] for d in self.drives]

    def locate(self, gid: int) -> tuple[DriveInfo, int]:
        if not 0 <= gid < len(self):
            raise StoreError(f"{self.root}: scan {gid} out of range (store holds {len(self)})")
        k = int(np.searchsorted(self.first, gid, side="right")) - 1
        return self.drives[k], gid - int(self.first[k])

    def scan(self, gid: int) -> Scan:
        """Scan ``gid``, read from disk (points as float64, as every ``Scan``)."""
        d, i = self.locate(gid)
        lo, hi = _rows(d.path / "offsets.npy").read(i, i + 2).tolist()
        poses = [_rows(d.path / f"{k}.npy").read(i, i + 1)[0] for k in ("coarse", "gt")]
        return Scan(
            points=_rows(d.path / "points.npy").read(lo, hi),
            features=_rows(d.path / "features.npy").read(lo, hi).copy(),
            feature_names=d.feature_names,
            stamp_ns=int(_rows(d.path / "stamps.npy").read(i, i + 1)[0]),
            frame_id=d.frames[int(_rows(d.path / "frames.npy").read(i, i + 1)[0])],
            T_map_from_sensor_coarse=None if np.isnan(poses[0][0, 0]) else poses[0].copy(),
            T_map_from_sensor_gt=None if np.isnan(poses[1][0, 0]) else poses[1].copy(),
            drive=d.name,
            index=i,
        )

    def table(self) -> ScanTable:
        """The mining view of every scan (stamps and poses: ~300 bytes a scan, for mining only)."""
        return ScanTable.concat(
            [
                table_from_poses(
                    d.name,
                    _rows(d.path / "stamps.npy").all(),
                    _rows(d.path / "coarse.npy").all(),
                    _rows(d.path / "gt.npy").all(),
                )
                for d in self.drives
            ]
        )

    def poses(self, kind: str) -> np.ndarray:
        """(n, 4, 4) ``T_map_from_sensor`` of every scan, ``kind`` "coarse" or "gt" (NaN where
        the recording had none)."""
        if kind not in ("coarse", "gt"):
            raise StoreError(f"pose kind must be 'coarse' or 'gt', got {kind!r}")
        parts = [_rows(d.path / f"{kind}.npy").all() for d in self.drives]
        return np.concatenate(parts) if parts else np.zeros((0, 4, 4))

    def disk_bytes(self) -> int:
        return sum(f.stat().st_size for d in self.drives for f in d.path.iterdir())


def remove_partials(root: Path) -> int:
    """Delete what stopped writers left (``.partial-*`` drive folders); returns how many."""
    gone = 0
    for p in (root / "drives").glob(f"{PARTIAL}*"):
        shutil.rmtree(p, ignore_errors=True)
        gone += 1
    return gone
