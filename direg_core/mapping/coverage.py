"""Where a drive is tied to no other drive: stretches that only its GNSS and odometry place.

A scan is *tied* when a cross-drive or facing edge that the robust kernel still trusts (weight
at least ``TIE_WEIGHT`` at the solution) touches it. A stretch is a run of consecutive untied
scans of one drive. Along it, only the drive's own odometry (carried in from the tied scans at
either end) and its GNSS place the map, so the error grows with the stretch's length (on the
default fleet the optimised map's largest errors lie in such stretches: docs/MAPPING.md).
``direg align`` lists the long ones in ``align.json`` and ``report.md``, so that a user knows
which parts of the map to trust less, or where one more drive would help.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from direg_core.mapping.graph import EDGE_KINDS, PoseGraph

# Half of the Cauchy kernel's weight: an edge below it pulls less than half as hard as a trusted
# one, so the scans it touches are not counted as tied to the other drive.
TIE_WEIGHT = 0.5


def tied_scans(graph: PoseGraph, edge_weight: np.ndarray) -> np.ndarray:
    """(n,) bool: the scan has a trusted cross-drive or facing edge."""
    codes = [EDGE_KINDS.index("cross_drive"), EDGE_KINDS.index("facing")]
    trusted = np.isin(graph.kind, codes) & (np.asarray(edge_weight) >= TIE_WEIGHT)
    tied = np.zeros(len(graph), bool)
    tied[graph.edges[trusted].ravel()] = True
    return tied


def untied_stretches(
    graph: PoseGraph, tied: np.ndarray, poses: np.ndarray, min_length_m: float
) -> list[dict[str, Any]]:
    """The runs of untied scans at least ``min_length_m`` long (along ``poses``), longest first:
    drive, first and last scan index and stamp (ns), scans, length (m), and ``rows`` (their
    vertex rows, for the caller's error figures; not written out)."""
    out: list[dict[str, Any]] = []
    for d, name in enumerate(graph.drive_names):
        rows = np.flatnonzero(graph.drive == d)
        rows = rows[np.argsort(graph.index[rows])]
        free = ~tied[rows]
        # Starts and ends of the runs of True in ``free``.
        edges = np.diff(np.r_[0, free.astype(np.int8), 0])
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
            run = rows[a:b]
            # The stretch reaches from the last tied scan before it to the first after it.
            span = rows[max(a - 1, 0) : min(b + 1, len(rows))]
            length = float(np.linalg.norm(np.diff(poses[span, :2], axis=0), axis=1).sum())
            if length < min_length_m:
                continue
            out.append(
                {
                    "drive": name,
                    "first_index": int(graph.index[run[0]]),
                    "last_index": int(graph.index[run[-1]]),
                    "first_stamp_ns": int(graph.stamp[run[0]]),
                    "last_stamp_ns": int(graph.stamp[run[-1]]),
                    "scans": len(run),
                    "length_m": length,
                    "rows": run,
                }
            )
    return sorted(out, key=lambda s: -s["length_m"])
