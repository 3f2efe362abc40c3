"""Astyx HiRes2019: real 3+1D automotive radar frames (x, y, z, v_r, magnitude), no ego poses.

Data: ``astyx_hires2019_radar/`` (see its PROVENANCE.md): ``astyx_hires2019_radar_6455.npz`` with
546 (N, 5) float32 arrays ``f000000 … f000545``, columns ``X Y Z V_r Mag`` in the radar frame
(X forward, Y left, Z up); the demo set as the original text files. ``Mag`` is the return magnitude
(dB-like, not calibrated RCS) and becomes feature 'rcs', the channel that plays RCS's role.
Without poses there is no GT between frames; ``astyx_synthetic_pairs`` makes pairs with a known
transform from single real frames, for pipeline tests (not a registration benchmark).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from direg_core.cloud import Scan, ScanPair
from direg_core.errors import DiregInputError
from direg_core.transforms import apply, invert, se2

NPZ = "astyx_hires2019_radar_6455.npz"
FEATURES = ("rcs", "v_r")


def _scan(arr: np.ndarray, index: int, where: str) -> Scan:
    if arr.ndim != 2 or arr.shape[1] != 5:
        raise DiregInputError(f"{where}: expected (N, 5) columns X Y Z V_r Mag, got {arr.shape}")
    return Scan(
        points=arr[:, :3],
        features=arr[:, [4, 3]].astype(np.float32),
        feature_names=FEATURES,
        frame_id="radar",
        drive="astyx",
        index=index,
    )


def load_astyx_frames(root: str | Path, indices: Sequence[int] | None = None) -> list[Scan]:
    """HiRes2019 frames as Scans (features 'rcs' = Mag, 'v_r'); ``indices`` default all."""
    path = Path(root) / NPZ
    if not path.is_file():
        raise DiregInputError(f"Astyx file {path} not found")
    with np.load(path) as npz:
        keys = sorted(npz.files)
        wanted = range(len(keys)) if indices is None else indices
        out = []
        for i in wanted:
            key = f"f{int(i):06d}"
            if key not in npz.files:
                raise DiregInputError(f"{path} has no frame {key} ({len(keys)} frames)")
            out.append(_scan(npz[key], int(i), f"{path}[{key}]"))
    return out


def load_astyx_txt(path: str | Path) -> Scan:
    """One frame in the original text format (blank line, header ``X Y Z V_r Mag``, rows)."""
    p = Path(path)
    if not p.is_file():
        raise DiregInputError(f"Astyx frame {p} not found")
    try:
        arr = np.loadtxt(p, skiprows=2, ndmin=2)
    except ValueError as e:
        raise DiregInputError(f"{p}: not an Astyx X Y Z V_r Mag table: {e}") from None
    return _scan(arr, int(p.stem) if p.stem.isdigit() else 0, str(p))


def astyx_synthetic_pairs(
    scans: Sequence[Scan],
    *,
    max_translation: float = 5.0,
    max_yaw_deg: float = 10.0,
    keep_fraction: float = 0.8,
    seed: int = 0,
) -> list[ScanPair]:
    """One pair per frame: target = the frame, source = a random planar motion of a random
    ``keep_fraction`` of its points, so ``T_gt`` (= T_target_from_source) is known exactly."""
    rng = np.random.default_rng(seed)
    pairs = []
    for s in scans:
        tx, ty = rng.uniform(-max_translation, max_translation, 2)
        T = se2(tx, ty, np.radians(rng.uniform(-max_yaw_deg, max_yaw_deg)))
        keep = np.sort(rng.choice(len(s), size=max(1, int(keep_fraction * len(s))), replace=False))
        src = Scan(
            points=apply(invert(T), s.points[keep]),
            features=s.features[keep],
            feature_names=s.feature_names,
            frame_id=s.frame_id,
            drive=s.drive,
            index=s.index,
        )
        pairs.append(
            ScanPair(
                source=src, target=s, T_prior=np.eye(4), T_gt=T, name=f"astyx:{s.index}:synthetic"
            )
        )
    return pairs
