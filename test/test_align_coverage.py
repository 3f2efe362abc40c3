"""direg align's untied stretches: runs of a drive's scans that no trusted cross-drive or facing
edge ties to another drive, found, measured and listed in the report."""

from __future__ import annotations

import numpy as np

from direg_core.mapping.coverage import TIE_WEIGHT, tied_scans, untied_stretches
from direg_core.mapping.graph import EDGE_KINDS, PoseGraph
from direg_core.mapping.report import _untied_markdown

ODO, CROSS, FACING = (EDGE_KINDS.index(k) for k in ("odometry", "cross_drive", "facing"))


def _two_drives(n: int = 40, step_m: float = 3.0) -> tuple[PoseGraph, np.ndarray]:
    """Two drives of n scans along x; cross-drive edges at scans 0-9, a facing edge at scan 30,
    an edge at scan 20 that the kernel distrusts; poses (x, y, yaw)."""
    poses = np.vstack([np.c_[np.arange(n) * step_m, np.full(n, y), np.zeros(n)] for y in (0, 4)])
    odo = [(d * n + k, d * n + k + 1) for d in (0, 1) for k in range(n - 1)]
    ties = [(k, n + k) for k in range(10)] + [(30, n + 30), (20, n + 20)]
    edges = np.array(odo + ties)
    kind = np.array([ODO] * len(odo) + [CROSS] * 10 + [FACING, CROSS])
    weight = np.ones(len(edges))
    weight[-1] = TIE_WEIGHT / 2
    graph = PoseGraph(
        drive_names=["a", "b"],
        drive=np.repeat([0, 1], n),
        index=np.tile(np.arange(n), 2),
        stamp=np.tile(np.arange(n) * 100_000_000, 2),
        initial=poses,
        prior=poses,
        prior_information=np.eye(3),
        edges=edges,
        kind=kind,
        z=np.zeros((len(edges), 3)),
        information=np.repeat(np.eye(3)[None], len(edges), 0),
    )
    return graph, weight


def test_a_stretch_is_the_run_between_trusted_ties_and_a_distrusted_edge_does_not_tie() -> None:
    graph, weight = _two_drives()
    tied = tied_scans(graph, weight)
    assert tied[:10].all() and tied[30] and not tied[20] and not tied[10:30].any()
    stretches = untied_stretches(graph, tied, graph.prior, min_length_m=20.0)
    # Per drive: scans 10-29 (from scan 9 to 30: 21 steps of 3 m) and 31-39 (scan 30 to 39).
    got = [(s["drive"], s["first_index"], s["last_index"], s["scans"]) for s in stretches]
    assert got == [("a", 10, 29, 20), ("b", 10, 29, 20), ("a", 31, 39, 9), ("b", 31, 39, 9)]
    assert np.isclose(stretches[0]["length_m"], 63.0) and np.isclose(stretches[2]["length_m"], 27.0)
    assert stretches[0]["first_stamp_ns"] == 1_000_000_000
    assert list(stretches[0]["rows"]) == list(range(10, 30))
    # Shorter than the floor: left out.
    long_only = untied_stretches(graph, tied, graph.prior, min_length_m=30.0)
    assert [s["scans"] for s in long_only] == [20, 20]
    # Everything tied: none.
    assert untied_stretches(graph, np.ones(len(graph), bool), graph.prior, 0.0) == []


def test_the_report_lists_the_stretches_with_their_errors_where_ground_truth_is_known() -> None:
    graph, weight = _two_drives()
    tied = tied_scans(graph, weight)
    stretches = untied_stretches(graph, tied, graph.prior, 20.0)
    for s in stretches:
        s.pop("rows")
        s["gnss_rmse_m"], s["optimised_rmse_m"] = 3.0, 0.5
    u = {
        "min_length_m": 20.0,
        "tied_scans": int(tied.sum()),
        "scans_in_stretches": 58,
        "stretches": stretches,
    }
    text = "\n".join(_untied_markdown(u, len(graph)))
    assert "22 of 80 scans are tied" in text and "4 stretches of 20 m or more (58 scans)" in text
    assert "| a | 10–29 | 63 | 3.00 | 0.50 |" in text
    u["stretches"] = []
    assert "No drive has an untied stretch of 20 m" in "\n".join(_untied_markdown(u, 80))
