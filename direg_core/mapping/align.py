"""``direg align``: a fleet's scans → registration edges → pose graph (g2o) → robust GTSAM
solution → corrected trajectories (TUM), measured against ground truth where the store has it.

    cfg = DiregConfig()
    result = align_store(ScanStore("fleet_store"), "runs/train/best.pt", Path("runs/align"),
                         cfg.align, cfg.data.mining)
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from direg_core.config import PairMiningConfig
from direg_core.errors import ConfigError, DiregInputError
from direg_core.io.mining import ScanTable
from direg_core.mapping.config import AlignConfig
from direg_core.mapping.edges import (
    Measured,
    edge_information,
    edge_pairs,
    gate,
    load_registrations,
    register_pairs,
    registration_key,
    save_registrations,
)
from direg_core.mapping.gnss import GnssErrorModel
from direg_core.mapping.graph import EDGE_KINDS, PoseGraph, between, compose, pose2, write_g2o
from direg_core.mapping.optimize import Solution, solve
from direg_core.store.scan_store import ScanStore

# Where ``direg align`` keeps its registrations: a second run with other graph options (kernel,
# sigmas, gates) solves again in seconds instead of registering again.
REGISTRATIONS = "registrations.npz"


def _subset(table: ScanTable, keep: np.ndarray) -> ScanTable:
    return ScanTable(
        table.drive_names,
        table.drive[keep],
        table.index[keep],
        table.stamp[keep],
        table.xy[keep],
        table.yaw[keep],
        table.place[keep],
    )


@dataclass
class Fleet:
    """The scans that become vertices (those with a GNSS pose): their store ids and table."""

    gid: np.ndarray
    table: ScanTable
    gnss: np.ndarray  # (n, 3)
    gt: np.ndarray  # (n, 3), NaN where unknown

    @staticmethod
    def of(store: ScanStore) -> Fleet:
        table = store.table()
        keep = np.flatnonzero(table.has_coarse)
        if not len(keep):
            raise DiregInputError(
                f"{store.root}: no scan has a coarse (GNSS) pose; direg align needs them as the "
                "graph's priors (data.coarse_topic when indexing)"
            )
        return Fleet(
            keep,
            _subset(table, keep),
            pose2(store.poses("coarse")[keep]),
            pose2(store.poses("gt")[keep]),
        )


def gnss_information(fleet: Fleet, cfg: AlignConfig) -> np.ndarray:
    """3x3 information of one GNSS fix as an independent prior (``align.gnss_model``
    independent, and graph.g2o): the total sigma of the receiver's model, inflated for the walk's
    correlation time over the fleet's median scan period, so that the fixes within it count as
    one measurement, then scaled by ``align.gnss_prior_scale``."""
    model = GnssErrorModel.of(cfg)
    sigma = model.total
    t = fleet.table
    order = np.lexsort((t.index, t.drive))
    same = t.drive[order][1:] == t.drive[order][:-1]
    dt = np.diff(t.stamp[order])[same] / 1e9
    if len(dt) and np.median(dt) > 0:
        sigma = sigma * np.sqrt(np.maximum(1.0, 2 * model.tau / float(np.median(dt))))
    return np.diag(1.0 / (cfg.gnss_prior_scale * sigma) ** 2)


def bridges(fleet: Fleet, edges: np.ndarray, kind: np.ndarray) -> np.ndarray:
    """(b, 2) consecutive scans of a drive (target, source) with no gap-1 odometry edge."""
    t = fleet.table
    order = np.lexsort((t.index, t.drive))
    steps = np.stack([order[:-1], order[1:]], 1)[t.drive[order][1:] == t.drive[order][:-1]]
    odo = edges[kind == EDGE_KINDS.index("odometry")]
    have = set(map(tuple, odo.tolist()))
    return np.array([s for s in steps.tolist() if tuple(s) not in have], np.int64).reshape(-1, 2)


def build_graph(
    fleet: Fleet, pairs: np.ndarray, kinds: np.ndarray, m: Measured, cfg: AlignConfig
) -> tuple[PoseGraph, Counter[str]]:
    """Vertices = ``fleet``'s scans (rows of its table); an edge per registered pair that passes
    the gates, target first (the pair's pose is the source's in the target's frame), and a GNSS
    bridge per missing step; with the count of pairs left out, by reason."""
    keep, why = gate(pairs, kinds, fleet.gnss, m, cfg)
    edges = np.stack([pairs[keep, 1], pairs[keep, 0]], 1).reshape(-1, 2)
    kind = kinds[keep]
    z, info = m.z[keep], edge_information(m.covariance[keep], cfg)
    gap = bridges(fleet, edges, kind)
    bridge_sigma = np.array(
        [cfg.bridge_sigma_m, cfg.bridge_sigma_m, np.radians(cfg.bridge_sigma_deg)]
    )
    t = fleet.table
    graph = PoseGraph(
        drive_names=t.drive_names,
        drive=t.drive,
        index=t.index,
        stamp=t.stamp,
        initial=fleet.gnss.copy(),
        prior=fleet.gnss.copy(),
        prior_information=gnss_information(fleet, cfg),
        edges=np.concatenate([edges, gap]),
        kind=np.concatenate([kind, np.full(len(gap), EDGE_KINDS.index("gnss_step"))]),
        z=np.concatenate([z, between(fleet.gnss[gap[:, 0]], fleet.gnss[gap[:, 1]])]),
        information=np.concatenate(
            [info, np.repeat(np.diag(1.0 / bridge_sigma**2)[None], len(gap), 0)]
        ),
    )
    return graph, why


def odometry_chain(graph: PoseGraph) -> np.ndarray:
    """Each drive's odometry edges composed from its first GNSS fix; the GNSS motion bridges a
    step whose registration failed."""
    sel = graph.of_kind("odometry") | graph.of_kind("gnss_step")
    step = {(int(i), int(j)): z for (i, j), z in zip(graph.edges[sel], graph.z[sel], strict=True)}
    out = graph.prior.copy()
    order = np.lexsort((graph.index, graph.drive))
    for prev, k in zip(order[:-1], order[1:], strict=True):
        if graph.drive[prev] == graph.drive[k]:
            z = step.get((int(prev), int(k)))
            if z is None:
                z = between(graph.prior[prev], graph.prior[k])
            out[k] = compose(out[prev], z)
    return out


@dataclass
class AlignResult:
    graph: PoseGraph
    solution: Solution
    chain: np.ndarray
    measured: Measured
    kinds: np.ndarray
    dropped: Counter[str]  # registered or not, pairs that did not become edges, by reason
    timings: dict[str, float] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)  # align.json, once written


def register_fleet(
    store: ScanStore,
    checkpoint: Path,
    mining: PairMiningConfig,
    cfg: AlignConfig,
    device: str = "cpu",
    progress: bool = True,
    cache: Path | None = None,
    registration: dict[str, Any] | None = None,
) -> tuple[Fleet, np.ndarray, np.ndarray, Measured]:
    """The registration stage (the slow part): fleet, pairs (fleet rows), kinds, results. With
    ``cache``, results saved there for the same store, checkpoint and options are reused, and
    new ones are saved there. ``registration``: nested overrides of the checkpoint's
    registration settings (``config_io.with_registration``)."""
    from direg_core.config_io import with_registration
    from direg_core.training.checkpoint import load_checkpoint

    if "views" in (registration or {}).get("registrar", {}):
        raise ConfigError(
            "direg align registers with align.views, not registrar.views: set align.views instead"
        )
    model_cfg = with_registration(load_checkpoint(checkpoint).config, registration)
    dim = model_cfg.voxel.dim
    if dim != 2:
        # The graph, its g2o file, the GNSS priors and the trajectory errors are SE(2): a 3-D
        # model's poses would lose z, roll and pitch without a word.
        raise DiregInputError(
            f"{checkpoint}: a {dim}-D model (voxel.dim {dim}); direg align builds SE(2) pose "
            "graphs of 2-D scans (radar), SE(3) graphs are not supported yet"
        )
    fleet = Fleet.of(store)
    key = registration_key(store, checkpoint, mining, cfg, model_cfg)
    done = load_registrations(cache, key) if cache is not None else None
    if done is not None:
        return (fleet, *done)
    rows, kinds = edge_pairs(fleet.table, mining, cfg)
    measured = register_pairs(
        store, checkpoint, fleet.gid[rows].reshape(-1, 2), kinds, cfg, device, progress,
        registration,
    )  # fmt: skip
    if cache is not None:
        save_registrations(cache, key, rows, kinds, measured)
    return fleet, rows, kinds, measured


def solve_fleet(
    fleet: Fleet, rows: np.ndarray, kinds: np.ndarray, measured: Measured, cfg: AlignConfig
) -> AlignResult:
    """The graph of registered pairs, solved, and the odometry-only chain beside it."""
    t0 = time.perf_counter()
    graph, dropped = build_graph(fleet, rows, kinds, measured, cfg)
    solution = solve(graph, cfg)
    return AlignResult(
        graph,
        solution,
        odometry_chain(graph),
        measured,
        kinds,
        dropped,
        {"solve_s": time.perf_counter() - t0},
    )


def align_store(
    store: ScanStore,
    checkpoint: str | Path,
    out: Path,
    cfg: AlignConfig,
    mining: PairMiningConfig,
    device: str = "cpu",
    progress: bool = True,
    registration: dict[str, Any] | None = None,
) -> AlignResult:
    """Register, build, solve and write the fleet's graph into ``out`` (``write_outputs``);
    ``registration``: overrides of the checkpoint's registration settings."""
    from direg_core.mapping.report import write_outputs

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    fleet, rows, kinds, measured = register_fleet(
        store, Path(checkpoint), mining, cfg, device, progress, out / REGISTRATIONS, registration
    )
    register_s = time.perf_counter() - t0
    result = solve_fleet(fleet, rows, kinds, measured, cfg)
    result.timings["register_s"] = register_s
    write_g2o(result.graph, out / "graph.g2o")
    result.summary = write_outputs(result, fleet, out, mining, cfg.report_untied_m)
    return result
