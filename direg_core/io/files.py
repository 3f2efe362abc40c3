"""Clouds and poses on disk: .npy / .pcd / .ply clouds, pairs CSV files, 4x4 matrix text files.

``load_cloud`` returns a ``Scan`` whatever the format; files with named fields (PCD, PLY,
structured .npy) give features by name with the same aliases as PointCloud2 (asking for 'rcs'
reads an 'intensity' field), plain .npy arrays by column position. Every error names the file and
says what was expected.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from direg_core.cloud import Scan, ScanPair, dimension_mismatch
from direg_core.errors import DiregInputError
from direg_core.io.cloud_formats import read_pcd, read_ply, write_pcd, write_ply
from direg_core.io.pointcloud2 import alias_group, resolve_feature_field
from direg_core.transforms import is_rigid

CLOUD_SUFFIXES = (".npy", ".pcd", ".ply")


# ---------------------------------------------------------------------------------------------
# Clouds
# ---------------------------------------------------------------------------------------------
def load_cloud(
    path: str | Path,
    feature_names: Sequence[str] = (),
    *,
    dim: int | None = None,
    expected_by: str = "the model",
) -> Scan:
    """Read a cloud file into a ``Scan`` (``frame_id`` = the file's stem).

    ``feature_names``: the per-point channels wanted, by name. A plain N x K ``.npy`` array is read
    by position: x, y[, z] (``dim`` = 2 or 3 coordinates; with dim 2 or None a z column is also
    accepted) then one column per feature. Points with a non-finite value in any used column are
    dropped.
    ``expected_by`` names the consumer in errors ("the checkpoint expects ..."). A cloud that does
    not fit ``dim`` (a room read for the 2-D radar setting, a planar scan for a 3-D one) is refused;
    ``dim`` None reads whatever is stored and checks nothing.
    """
    scan = _read_cloud(Path(path), feature_names, dim, expected_by)
    why = None if dim is None else dimension_mismatch(scan.points, dim)
    if why:
        raise DiregInputError(f"{path}: {why}")
    return scan


def _read_cloud(p: Path, feature_names: Sequence[str], dim: int | None, expected_by: str) -> Scan:
    if not p.is_file():
        raise DiregInputError(f"cloud file {p} not found")
    suffix = p.suffix.lower()
    if suffix == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise DiregInputError(f"{p} is not a readable .npy array: {e}") from None
        if arr.dtype.names is not None:
            fields = {n: arr[n].reshape(len(arr), -1) for n in arr.dtype.names}
            return _scan_from_fields(p, fields, feature_names)
        return _scan_from_matrix(p, arr, feature_names, dim, expected_by)
    if suffix == ".pcd":
        return _scan_from_fields(p, read_pcd(p), feature_names)
    if suffix == ".ply":
        return _scan_from_fields(p, read_ply(p), feature_names)
    raise DiregInputError(
        f"{p}: unsupported cloud format '{p.suffix}' (supported: {', '.join(CLOUD_SUFFIXES)})"
    )


def _layouts(dim: int | None, feats: Sequence[str]) -> list[tuple[str, ...]]:
    coords = [("x", "y", "z")] if dim == 3 else [("x", "y"), ("x", "y", "z")]
    return [c + tuple(feats) for c in coords]


def _scan_from_matrix(
    p: Path, arr: np.ndarray, feats: Sequence[str], dim: int | None, expected_by: str
) -> Scan:
    if dim not in (2, 3, None):
        raise DiregInputError(f"dim must be 2 or 3, got {dim}")
    if arr.ndim != 2 or arr.dtype.kind not in "iuf":
        raise DiregInputError(
            f"{p.name} holds a {arr.dtype} array of shape {arr.shape}; expected "
            f"an N x K numeric array"
        )
    layouts = _layouts(dim, feats)
    layout = next((lay for lay in layouts if len(lay) == arr.shape[1]), None)
    if layout is None:
        want = " or ".join(f"{len(lay)} ({', '.join(lay)})" for lay in layouts)
        raise DiregInputError(f"{p.name} has {arr.shape[1]} columns; {expected_by} expects {want}")
    fields = {name: arr[:, k : k + 1] for k, name in enumerate(layout)}
    return _scan_from_fields(p, fields, feats)


def _scan_from_fields(p: Path, fields: dict[str, np.ndarray], feats: Sequence[str]) -> Scan:
    """Scan from named (N, count) columns: x, y required, z optional, features by alias."""
    names = list(fields)
    for c in ("x", "y"):
        if c not in fields:
            raise DiregInputError(f"{p.name} has no '{c}' field (fields: {', '.join(names)})")
    n = len(fields["x"])
    pts = np.zeros((n, 3))
    for k, c in enumerate("xyz"):
        if c in fields:
            pts[:, k] = fields[c][:, 0]
    cols = []
    for f in feats:
        src = resolve_feature_field(f, names)
        if src is None:
            raise DiregInputError(
                f"{p.name} has no field for feature '{f}' (looked for "
                f"{', '.join(alias_group(f))}; fields: {', '.join(names)})"
            )
        cols.append(fields[src][:, 0].astype(np.float32))
    feat = np.stack(cols, axis=1) if cols else np.zeros((n, 0), np.float32)
    keep = np.isfinite(pts).all(axis=1) & np.isfinite(feat).all(axis=1)
    return Scan(points=pts[keep], features=feat[keep], feature_names=tuple(feats), frame_id=p.stem)


def save_cloud(path: str | Path, scan: Scan, *, binary: bool = True) -> Path:
    """Write a scan as .npy (N x (3 + C) float64), .pcd or .ply (float32 x, y, z + features)."""
    p = Path(path)
    suffix = p.suffix.lower()
    cols = np.hstack([scan.points, scan.features.astype(np.float64)])
    names = ["x", "y", "z", *scan.feature_names]
    if suffix == ".npy":
        np.save(p, cols)
        return p
    if suffix not in (".pcd", ".ply"):
        raise DiregInputError(
            f"{p}: cannot write '{p.suffix}' (supported: {', '.join(CLOUD_SUFFIXES)})"
        )
    write = write_pcd if suffix == ".pcd" else write_ply
    p.write_bytes(write(names, cols.astype("<f4"), binary=binary))
    return p


# ---------------------------------------------------------------------------------------------
# Matrices and pairs CSV
# ---------------------------------------------------------------------------------------------
def matrix_from_numbers(values: Sequence[float] | np.ndarray, where: str) -> np.ndarray:
    """4x4 from 16 numbers (row-major), 12 (3x4) or 9 (a 3x3 SE(2) matrix, embedded)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 16:
        T = v.reshape(4, 4)
    elif v.size == 12:
        T = np.vstack([v.reshape(3, 4), [0, 0, 0, 1]])
    elif v.size == 9:
        M = v.reshape(3, 3)
        if not np.allclose(M[2], [0, 0, 1], atol=1e-6):
            raise DiregInputError(
                f"{where}: a 3x3 matrix must be SE(2) with last row 0 0 1, got {M[2].tolist()}"
            )
        T = np.eye(4)
        T[:2, :2], T[:2, 3] = M[:2, :2], M[:2, 2]
    else:
        raise DiregInputError(
            f"{where}: expected 16 numbers (4x4), 12 (3x4) or 9 (3x3 SE(2)), got {v.size}"
        )
    if not is_rigid(T, atol=1e-3):
        raise DiregInputError(
            f"{where}: not a rigid transform (rotation not orthonormal, or last "
            f"row not 0 0 0 1): {T.tolist()}"
        )
    return T


def load_matrix_txt(path: str | Path) -> np.ndarray:
    """A 4x4 rigid transform from a whitespace-separated text file (4x4, 3x4 or 3x3 SE(2))."""
    p = Path(path)
    if not p.is_file():
        raise DiregInputError(f"matrix file {p} not found")
    try:
        vals = np.loadtxt(p, comments="#", ndmin=1)
    except ValueError as e:
        raise DiregInputError(f"{p}: not a matrix of numbers: {e}") from None
    return matrix_from_numbers(vals, str(p))


def save_matrix_txt(path: str | Path, T: np.ndarray) -> Path:
    """Write a 4x4 matrix as text, full precision."""
    np.savetxt(path, np.asarray(T, dtype=np.float64).reshape(4, 4), fmt="%.17g")
    return Path(path)


class PairEntry(NamedTuple):
    """One row of a pairs CSV: cloud paths (absolute) and transforms (None where empty)."""

    source: Path
    target: Path
    T_target_from_source: np.ndarray | None
    prior: np.ndarray | None


PAIRS_HEADER = ("source", "target", "T_target_from_source", "prior")


def read_pairs_csv(path: str | Path) -> list[PairEntry]:
    """Rows of ``source,target,T_target_from_source[,prior]`` (16 numbers row-major,
    space-separated; an empty cell is None). Cloud paths are relative to the CSV's folder unless
    absolute."""
    p = Path(path)
    if not p.is_file():
        raise DiregInputError(f"pairs file {p} not found")
    with p.open(newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise DiregInputError(
            f"{p} is empty; expected a header {','.join(PAIRS_HEADER[:3])}[,prior]"
        )
    head = tuple(c.strip() for c in rows[0])
    if head not in (PAIRS_HEADER[:3], PAIRS_HEADER):
        raise DiregInputError(
            f"{p}: header is {','.join(head)}; expected {','.join(PAIRS_HEADER[:3])}[,prior]"
        )
    out = []
    for k, row in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        if len(row) < 2 or len(row) > len(head):
            raise DiregInputError(f"{p}:{k}: expected {len(head)} columns, got {len(row)}")
        row = row + [""] * (len(head) - len(row))

        def matrix(cell: str, col: str, line: int = k) -> np.ndarray | None:
            if not cell.strip():
                return None
            try:
                nums = [float(v) for v in cell.split()]
            except ValueError:
                raise DiregInputError(
                    f"{p}:{line}: {col} is not a list of numbers: {cell!r}"
                ) from None
            return matrix_from_numbers(nums, f"{p}:{line} {col}")

        out.append(
            PairEntry(
                p.parent / row[0].strip(),
                p.parent / row[1].strip(),
                matrix(row[2], "T_target_from_source"),
                matrix(row[3], "prior") if len(head) == 4 else None,
            )
        )
    return out


def write_pairs_csv(path: str | Path, entries: Iterable[PairEntry | tuple]) -> Path:
    """Write pairs as CSV (paths relative to the CSV's folder where possible)."""
    p = Path(path)
    rows = [PairEntry(*e) for e in entries]
    with_prior = any(e.prior is not None for e in rows)

    def rel(q: Path) -> str:
        try:
            return os.path.relpath(Path(q).resolve(), p.parent.resolve())
        except ValueError:  # another drive (Windows)
            return str(Path(q).resolve())

    def cell(T: np.ndarray | None) -> str:
        return "" if T is None else " ".join(f"{v:.17g}" for v in np.asarray(T).reshape(-1))

    with p.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(PAIRS_HEADER if with_prior else PAIRS_HEADER[:3])
        for e in rows:
            w.writerow(
                [rel(e.source), rel(e.target), cell(e.T_target_from_source)]
                + ([cell(e.prior)] if with_prior else [])
            )
    return p


def load_pairs_csv(
    path: str | Path,
    feature_names: Sequence[str] = (),
    *,
    dim: int | None = None,
    expected_by: str = "the model",
) -> list[ScanPair]:
    """The pairs of a pairs CSV with their clouds loaded (``load_cloud``; a cloud named by several
    rows is read once and shared): ``T_gt`` from the T column, ``T_prior`` from the prior column
    (identity and ``prior_known`` False where empty)."""
    cache: dict[Path, Scan] = {}

    def cloud(q: Path) -> Scan:
        if q not in cache:
            cache[q] = load_cloud(q, feature_names, dim=dim, expected_by=expected_by)
        return cache[q]

    return [
        ScanPair(
            source=cloud(e.source),
            target=cloud(e.target),
            T_prior=np.eye(4) if e.prior is None else e.prior,
            T_gt=e.T_target_from_source,
            name=f"{e.source.name}->{e.target.name}",
            prior_known=e.prior is not None,
        )
        for e in read_pairs_csv(path)
    ]
