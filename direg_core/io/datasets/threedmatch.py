"""3DMatch: ``gt.log`` files and the demo fragment pairs in ``../shared/data``.

``gt.log`` (the Redwood trajectory-log format) is blocks of 5 lines: ``i j N`` then a 4x4
row-major matrix that **maps fragment j into the frame of fragment i** (``p_i = T @ p_j``), i.e.
``T_i_from_j``. As a ``ScanPair`` fragment j is the source and fragment i the target, so
``T_gt = T_i_from_j`` is ``T_target_from_source`` with no inversion.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

import numpy as np

from direg_core.cloud import ScanPair
from direg_core.errors import DiregInputError
from direg_core.io.files import load_cloud, load_matrix_txt


class GtLogEntry(NamedTuple):
    """One gt.log block: fragments ``i`` (target), ``j`` (source), scene size ``n``,
    ``T_i_from_j``."""

    i: int
    j: int
    n_fragments: int
    T_i_from_j: np.ndarray


def read_gt_log(path: str | Path) -> list[GtLogEntry]:
    """All blocks of a gt.log, in file order."""
    p = Path(path)
    if not p.is_file():
        raise DiregInputError(f"gt.log {p} not found")
    lines = [ln.split() for ln in p.read_text().splitlines() if ln.strip()]
    if len(lines) % 5:
        raise DiregInputError(
            f"{p}: {len(lines)} non-empty lines, not a multiple of 5 "
            f"(header 'i j N' + 4 matrix rows per pair)"
        )
    out = []
    for b in range(0, len(lines), 5):
        try:
            i, j, n = (int(v) for v in lines[b])
            T = np.array([[float(v) for v in row] for row in lines[b + 1 : b + 5]])
        except ValueError:
            raise DiregInputError(
                f"{p}:{b + 1}: malformed block (expected 'i j N' and a 4x4 matrix)"
            ) from None
        if T.shape != (4, 4):
            raise DiregInputError(f"{p}:{b + 2}: matrix rows must have 4 numbers each")
        out.append(GtLogEntry(i, j, n, T))
    return out


def write_gt_log(path: str | Path, entries: Iterable[GtLogEntry]) -> Path:
    """Write blocks in the gt.log layout (tab-separated, %.8e as the benchmark files)."""
    p = Path(path)
    with p.open("w") as fh:
        for e in entries:
            fh.write(f"{e.i}\t {e.j}\t {e.n_fragments}\t\n")
            for row in np.asarray(e.T_i_from_j).reshape(4, 4):
                fh.write("\t ".join(f"{v: .8e}" for v in row) + "\t\n")
    return p


def gt_log_dict(entries: Iterable[GtLogEntry]) -> dict[tuple[int, int], np.ndarray]:
    """``{(i, j): T_i_from_j}``."""
    return {(e.i, e.j): e.T_i_from_j for e in entries}


# folder -> (target file, source file, T file, target fragment, source fragment)
DEMO_PAIRS = {
    "geotransformer_redkitchen_0_6": ("ref.npy", "src.npy", "T_0_from_6.txt", 0, 6),
    "predator_redkitchen_21_34": (
        "cloud_bin_21.npy",
        "cloud_bin_34.npy",
        "T_21_from_34.txt",
        21,
        34,
    ),
    "mac_redkitchen_0_7_fullres": ("des.pcd", "src.pcd", "T_0_from_7.txt", 0, 7),
}
SCENE = "7-scenes-redkitchen"


def load_demo_pairs(root: str | Path, names: Iterable[str] | None = None) -> list[ScanPair]:
    """The demo fragment pairs of ``3dmatch_demo_pairs/`` (default all three) as ScanPairs with
    ``T_gt`` from their ``T_i_from_j.txt`` and an identity prior; no features (3DMatch uses
    ones)."""
    root = Path(root)
    out = []
    for name in names if names is not None else DEMO_PAIRS:
        if name not in DEMO_PAIRS:
            raise DiregInputError(f"unknown 3DMatch demo pair '{name}' (known: {list(DEMO_PAIRS)})")
        tgt_file, src_file, T_file, i, j = DEMO_PAIRS[name]
        folder = root / name
        target, source = load_cloud(folder / tgt_file), load_cloud(folder / src_file)
        for scan, frag in ((target, i), (source, j)):
            scan.drive, scan.index, scan.frame_id = SCENE, frag, f"cloud_bin_{frag}"
        out.append(
            ScanPair(
                source=source,
                target=target,
                T_prior=np.eye(4),
                T_gt=load_matrix_txt(folder / T_file),
                name=f"{name}:{j}->{i}",
            )
        )
    return out
