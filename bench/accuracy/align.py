"""From relative poses to a fleet map: ``direg align`` on simulated fleets, against ground truth.

1. The default fleet (6 drives): the store and the 4,000-step checkpoint of
   ``bench.accuracy.store_vs_memory`` (made there first if missing: simulate, index, train).
2. ``direg align STORE --checkpoint CKPT --out WORK/align_6`` as a subprocess, with its defaults:
   wall time, peak RSS of the process and of its largest worker, and its ATE table (GNSS alone,
   odometry-only chaining, the optimised graph; whole fleet and held-out tiles; worst drive).
3. Robustness, in process, from that run's ``registrations.npz``: 10 % and 30 % of the kept
   cross-drive edges replaced by slides of 4-20 m along the road (the target's x axis, either
   sign, covariance kept; three draws each), solved with the Cauchy kernel at three widths (the
   default among them), Huber and no kernel; ``--robustness-only`` runs just this on the fleets
   already aligned in WORK (the larger ones with the Cauchy widths alone).
4. What the graph allows: the same edges with their ground-truth poses (perfect registrations,
   the same GNSS), with GNSS almost off (sigma 1 km: only the graph's own shape), and with the
   receiver's exact error model (``align.gnss_model=gauss_markov``); then the sigma added to every
   registration edge (``align.model_sigma_m`` / ``_deg``), on the measured edges.
5. Larger fleets (``--drives``, default 6 24): simulate, index and align each: time, RSS, ATE.
6. Where the large errors are: per fleet, the scans tied to another drive by a trusted edge
   against the untied ones (``direg_core.mapping.coverage``).

    python -m bench.accuracy.align [--drives 6 24] [--work DIR] [--checkpoint CKPT]

Figures are printed and written as JSON to ``--json`` (default runs/bench/align.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from bench.accuracy.align_robustness import (
    DEFAULT_STORE,
    ate_cells,
    fleet_store,
    load_registrations_of,
    print_robustness,
    robustness,
    robustness_only,
)
from bench.common import JSON_DIR, RUNS, add_json_arg, markdown_table, run_direg, write_json
from bench.perf.fleet import RSS_WRAPPER, run_measured, simulate_fleet
from direg_core.evaluation.trajectory import ate

STEPS = 4000  # the checkpoint's training steps (bench.accuracy.store_vs_memory's)
# Odometry gap sets the ablations compare with the default (align.odometry_gaps).
GAP_SETS = [[1], [1, 2], [1, 2, 4], [1, 4, 8], [1, 2, 4, 8], [1, 2, 3, 4, 6, 8]]


def _default_fleet(checkpoint: Path | None) -> tuple[Path, Path]:
    """The default world's store and ``checkpoint``; without one, the 4,000-step checkpoint of
    bench.accuracy.store_vs_memory (trained here when missing)."""
    base = DEFAULT_STORE.parent  # the same paths, so that the two benches share the run
    if not (base / "sim" / "sim_meta.json").is_file():
        run_direg("simulate", "--out", str(base / "sim"))
    if not (base / "store" / "store.json").is_file():
        run_direg("index", str(base / "sim"), "--out", str(base / "store"))
    if checkpoint is not None:
        if not checkpoint.is_file():
            raise SystemExit(f"--checkpoint {checkpoint}: no such file")
        return base / "store", checkpoint
    ckpt = base / "store_run" / "best.pt"
    if not ckpt.is_file():
        steps = ["--set", f"train.max_steps={STEPS}"]
        run_direg("train", "--data", str(base / "store"), "--out", str(ckpt.parent), *steps)
    return base / "store", ckpt


def _align(store: Path, ckpt: Path, out: Path) -> dict[str, Any]:
    (out / "registrations.npz").unlink(missing_ok=True)  # time the registrations too
    rss, wall = run_measured(
        RSS_WRAPPER, ["align", str(store), "--checkpoint", str(ckpt), "--out", str(out)]
    )
    summary = json.loads((out / "align.json").read_text())
    return {
        "wall_s": wall,
        "rss_mb": rss["self_mb"],
        "worker_rss_mb": rss["children_mb"],
        "scans": summary["scans"],
        "drives": summary["drives"],
        "edges": summary["edges"],
        "timings_s": summary["timings_s"],
        "errors": summary["errors"],
    }


def edge_errors(fleet: Any, rows: np.ndarray, m: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per registered pair against ground truth: its true pose, the error of its measured one
    (heading wrapped) and whether it is right (RTE < 0.5 m and RRE < 1 deg)."""
    from direg_core.mapping.graph import between, wrap

    gt = between(fleet.gt[rows[:, 1]], fleet.gt[rows[:, 0]])
    err = m.z - gt
    err[:, 2] = wrap(err[:, 2])
    right = m.ok & (np.hypot(err[:, 0], err[:, 1]) < 0.5) & (np.degrees(np.abs(err[:, 2])) < 1.0)
    return gt, err, right


def pair_gaps(fleet: Any, rows: np.ndarray) -> np.ndarray:
    """How many scans apart each pair's two scans are in their drives (odometry pairs' gap)."""
    return np.abs(fleet.table.index[rows[:, 0]] - fleet.table.index[rows[:, 1]])


def edge_quality(store: Path, out: Path) -> list[dict[str, Any]]:
    """Per edge kind (and odometry gap): pairs, registered, right (RTE < 0.5 m and RRE < 1 deg
    against ground truth), the right ones' heading error (std), mean error (x, y in the
    reference scan's frame; heading) and heading error per radian of turn, and what the gates
    keep."""
    from direg_core.config import DiregConfig
    from direg_core.mapping.edges import gate
    from direg_core.mapping.graph import EDGE_KINDS

    fleet, rows, kinds, m = load_registrations_of(store, out)
    keep, _ = gate(rows, kinds, fleet.gnss, m, DiregConfig().align)
    gt, err, right = edge_errors(fleet, rows, m)
    wrong = m.ok & (np.hypot(err[:, 0], err[:, 1]) > 1.0)
    gap = pair_gaps(fleet, rows)
    groups = [(f"odometry, gap {g}", (kinds == 0) & (gap == g)) for g in np.unique(gap[kinds == 0])]
    groups.append(("cross-drive", kinds == EDGE_KINDS.index("cross_drive")))
    groups.append(("facing (opposite directions)", kinds == EDGE_KINDS.index("facing")))
    out_rows = []
    for name, sel in groups:
        r = sel & right
        # A bias (mean error, or a heading error that grows with the turn) adds up along a
        # drive, where zero-mean noise partly cancels: the odometry chain's drift.
        slope = np.polyfit(gt[r, 2], err[r, 2], 1)[0] if r.sum() > 2 else float("nan")
        out_rows.append(
            {
                "edges": name,
                "pairs": int(sel.sum()),
                "registered": int((sel & m.ok).sum()),
                "right": int((sel & right).sum()),
                "wrong_over_1m": int((sel & wrong).sum()),
                "right_heading_std_deg": float(np.degrees(np.std(err[r, 2]))),
                "right_mean_error_x_cm": float(100 * np.mean(err[r, 0])),
                "right_mean_error_y_cm": float(100 * np.mean(err[r, 1])),
                "right_mean_heading_error_deg": float(np.degrees(np.mean(err[r, 2]))),
                "heading_error_per_turn": float(slope),
                "gates_keep_right": int((sel & right & keep).sum()),
                "gates_keep_wrong": int((sel & wrong & keep).sum()),
            }
        )
    return out_rows


def edge_sigmas(store: Path, out: Path) -> list[dict[str, Any]]:
    """The map against the sigma added to every registration edge (``align.model_sigma_m`` /
    ``_deg``), on the same registrations."""
    from direg_core.config import DiregConfig
    from direg_core.mapping.align import build_graph
    from direg_core.mapping.optimize import solve

    fleet, rows, kinds, measured = load_registrations_of(store, out)
    rows_out = []
    for sigma_m in (0.05, 0.1, 0.15):
        for sigma_deg in (0.15, 0.3, 0.5):
            cfg = dataclasses.replace(
                DiregConfig().align, model_sigma_m=sigma_m, model_sigma_deg=sigma_deg
            )
            graph, _ = build_graph(fleet, rows, kinds, measured, cfg)
            err = ate(solve(graph, cfg).poses, fleet.gt)
            rows_out.append({"sigma_m": sigma_m, "sigma_deg": sigma_deg, **err})
    return rows_out


def ablations(store: Path, ckpt: Path, work: Path) -> list[dict[str, Any]]:
    """The default graph against one change at a time, all from one set of registrations that
    also holds the odometry pairs of every gap in ``GAP_SETS`` (registered here, in process,
    cached in WORK/gaps_...): no facing pairs, other odometry gaps (pairs left out or added), no
    gates, the GNSS fixes without inflation and under the receiver's chain; and no odometry ICP
    (registered again)."""
    from direg_core.config import DiregConfig
    from direg_core.mapping.align import build_graph, register_fleet
    from direg_core.mapping.edges import (
        load_registrations,
        register_pairs,
        registration_key,
        save_registrations,
    )
    from direg_core.mapping.graph import EDGE_KINDS
    from direg_core.mapping.optimize import solve
    from direg_core.store.scan_store import ScanStore

    cfg0 = DiregConfig()
    default = list(cfg0.align.odometry_gaps)
    gap_sets = [g for g in GAP_SETS if g != default]
    wide_gaps = sorted({*default, *(g for s in gap_sets for g in s)})
    wide = dataclasses.replace(cfg0.align, odometry_gaps=wide_gaps)
    cache = work / ("gaps_" + "_".join(map(str, wide_gaps))) / "registrations.npz"
    cache.parent.mkdir(parents=True, exist_ok=True)
    fleet, rows, kinds, m = register_fleet(
        ScanStore(store), ckpt, cfg0.data.mining, wide, cache=cache
    )
    gap = pair_gaps(fleet, rows)
    no_gates = {
        "odometry_gate_m": 1e9,
        "odometry_gate_deg": 1e9,
        "max_ambiguity": 1e9,
        "max_cycle_error_m": 1e9,
    }
    untimed = {"gnss_tau_s": 0.0, "gnss_heading_tau_s": 0.0}
    # (label, option changes, odometry gaps, with facing pairs)
    variants: list[tuple[str, dict[str, Any], list[int], bool]] = [
        (f"default (odometry gaps {default})", {}, default, True),
        ("no facing pairs (align.facing_ahead_m=0)", {}, default, False),
        *((f"odometry gaps {g}", {}, g, True) for g in gap_sets),
        ("no gates", no_gates, default, True),
        ("no odometry heading gate", {"odometry_gate_deg": 1e9}, default, True),
        ("GNSS fixes not inflated (tau 0 s)", untimed, default, True),
        ("GNSS as the receiver's chain", {"gnss_model": "gauss_markov"}, default, True),
    ]
    out_rows = []
    for label, change, gaps, facing in variants:
        cfg = dataclasses.replace(cfg0.align, **change)
        sel = (kinds != 0) | np.isin(gap, gaps)
        if not facing:
            sel &= kinds != EDGE_KINDS.index("facing")
        graph, _ = build_graph(fleet, rows[sel], kinds[sel], m.take(sel), cfg)
        sol = solve(graph, cfg)
        out_rows.append({"variant": label, **ate(sol.poses, fleet.gt)})
    # Without ICP the odometry registrations differ: those are registered again (cached in
    # WORK/no_icp); ICP never touches the cross-drive and facing ones, which are kept.
    raw = dataclasses.replace(cfg0.align, odometry_icp_m=0.0)
    cache = work / "no_icp" / "registrations.npz"
    cache.parent.mkdir(parents=True, exist_ok=True)
    sel = (kinds != 0) | np.isin(gap, default)
    odo = sel & (kinds == 0)
    key = registration_key(ScanStore(store), ckpt, cfg0.data.mining, raw)
    loaded = load_registrations(cache, key)
    if loaded is None:
        again = register_pairs(
            ScanStore(store), ckpt, fleet.gid[rows[odo]].reshape(-1, 2), kinds[odo], raw
        )
        order = np.concatenate([np.flatnonzero(odo), np.flatnonzero(sel & ~odo)])
        both = again.join(m.take(sel & ~odo))
        save_registrations(cache, key, rows[order], kinds[order], both)
        loaded = load_registrations(cache, key)
    assert loaded is not None
    graph, _ = build_graph(fleet, *loaded, raw)
    sol = solve(graph, raw)
    label = "no odometry ICP (align.odometry_icp_m=0)"
    out_rows.append({"variant": label, **ate(sol.poses, fleet.gt)})
    return out_rows


def untied(store: Path, out: Path) -> dict[str, Any]:
    """Where the optimised map's large errors are: the scans that no trusted cross-drive or facing
    edge ties to another drive (``direg_core.mapping.coverage``) against the tied ones."""
    from direg_core.config import DiregConfig
    from direg_core.mapping.align import solve_fleet
    from direg_core.mapping.coverage import tied_scans
    from direg_core.mapping.report import aligned_errors

    summary = json.loads((out / "align.json").read_text())
    fleet, rows, kinds, m = load_registrations_of(store, out)
    res = solve_fleet(fleet, rows, kinds, m, DiregConfig().align)
    err = aligned_errors(res.solution.poses, fleet)
    tied = tied_scans(res.graph, res.solution.edge_weight)
    big = err > 1.5
    return {
        "scans": len(err),
        "tied_scans": int(tied.sum()),
        "tied_rmse_m": float(np.sqrt(np.mean(err[tied] ** 2))),
        "untied_rmse_m": float(np.sqrt(np.mean(err[~tied] ** 2))),
        "scans_over_1_5_m": int(big.sum()),
        "of_them_untied": int((big & ~tied).sum()),
        "stretches": len(summary["untied"]["stretches"]),
        "longest": summary["untied"]["stretches"][:3],
    }


def larger_fleet(n: int, work: Path, ckpt: Path) -> dict[str, Any]:
    sim = work / f"sim_{n}"
    simulate_fleet(n, sim, workers=0)
    store = work / f"store_{n}"
    if not (store / "store.json").is_file():
        run_direg("index", str(sim), "--out", str(store))
    return _align(store, ckpt, work / f"align_{n}")


COST_HEADER = ["drives", "scans", "pairs", "wall s", "register s", "solve s", "RSS MB"]
COST_HEADER += ["worker RSS MB", "ATE RMSE GNSS -> optimised"]


def _cost_row(n: str, r: dict[str, Any]) -> list[Any]:
    """One fleet's row of the time and memory table."""
    pairs = sum(v["pairs"] for v in r["edges"].values() if isinstance(v, dict) and "pairs" in v)
    opt, gnss = r["errors"]["optimised"]["fleet"], r["errors"]["gnss"]["fleet"]
    t = r["timings_s"]
    return [n, r["scans"], pairs, f"{r['wall_s']:.0f}", f"{t['register_s']:.0f}"] + [
        f"{t['solve_s']:.1f}",
        f"{r['rss_mb']:.0f}",
        f"{r['worker_rss_mb']:.0f}",
        f"{gnss['rmse']:.2f} -> {opt['rmse']:.2f}",
    ]


def _fmt(v: Any) -> str:
    return f"{v:.2f}" if isinstance(v, float) else str(v)


def _row(name: str, r: dict[str, Any]) -> list[Any]:
    f, h = r["fleet"], r["held_out"]
    return [
        name,
        f"{f['rmse']:.2f}",
        f"{f['median']:.2f}",
        f"{f['max']:.2f}",
        f"{h['rmse']:.2f}" if h else "–",
        f"{max(r['drives'].values()):.2f}",
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--drives", type=int, nargs="+", default=[6, 24])
    ap.add_argument("--work", type=Path, default=RUNS / "align")
    ap.add_argument("--checkpoint", type=Path, default=None, help="default: the 4,000-step one")
    ap.add_argument(
        "--robustness-only",
        action="store_true",
        help="only the wrong-edge tables, from the registrations of an earlier run in --work",
    )
    add_json_arg(ap, "align")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    if args.robustness_only:
        if args.json == JSON_DIR / "align.json":  # keep the full run's figures
            args.json = JSON_DIR / "align_robustness.json"
        write_json(args, {"robustness": robustness_only(args.drives, args.work)})
        return
    store, ckpt = _default_fleet(args.checkpoint)
    figures: dict[str, Any] = {"checkpoint": str(ckpt), "fleets": {}}
    default = _align(store, ckpt, args.work / "align_6")
    figures["fleets"]["6"] = default
    head = ["trajectory", "ATE RMSE", "median", "max", "held-out RMSE", "worst drive RMSE"]
    print("\n## Default fleet (6 drives), ATE (m) after one SE(2) alignment of the fleet\n")
    print(markdown_table(head, [_row(k, v) for k, v in default["errors"].items()]))
    e = default["edges"]
    print(f"\nedges: {json.dumps({k: v for k, v in e.items() if k != 'left_out'})}")
    print(f"left out: {json.dumps(e['left_out'])}")
    figures["edge_quality"] = edge_quality(store, args.work / "align_6")
    print("\n## Registrations against ground truth, and what the gates keep\n")
    keys = list(figures["edge_quality"][0])
    print(markdown_table(keys, [[_fmt(r[k]) for k in keys] for r in figures["edge_quality"]]))
    figures["robustness"] = robustness(store, args.work / "align_6")
    print_robustness("default fleet", figures["robustness"])
    figures["edge_sigmas"] = edge_sigmas(store, args.work / "align_6")
    print("\n## The sigma added to every registration edge, default fleet (ATE RMSE / median)\n")
    print(
        markdown_table(
            ["model_sigma_m", "model_sigma_deg", "ATE RMSE", "median", "max"],
            [[r["sigma_m"], r["sigma_deg"], *ate_cells(r)] for r in figures["edge_sigmas"]],
        )
    )
    figures["ablations"] = ablations(store, ckpt, args.work)
    print("\n## One change at a time (same registrations), default fleet\n")
    print(
        markdown_table(
            ["variant", "ATE RMSE", "median", "max"],
            [[r["variant"], *ate_cells(r)] for r in figures["ablations"]],
        )
    )
    for n in args.drives:
        if n != 6:
            figures["fleets"][str(n)] = larger_fleet(n, args.work, ckpt)
    print("\n## Where the large errors are: scans tied to another drive or not\n")
    figures["untied"] = {}
    for n in figures["fleets"]:
        u = untied(fleet_store(int(n), args.work), args.work / f"align_{n}")
        figures["untied"][n] = u
        print(
            f"{n} drives: {u['tied_scans']} of {u['scans']} scans tied (RMSE "
            f"{u['tied_rmse_m']:.2f} m), the others {u['untied_rmse_m']:.2f} m; "
            f"{u['of_them_untied']} of the {u['scans_over_1_5_m']} scans off by > 1.5 m are "
            f"untied; {u['stretches']} untied stretches of >= 50 m"
        )
    print("\n## Time and memory of direg align (2 workers)\n")
    print(markdown_table(COST_HEADER, [_cost_row(n, r) for n, r in figures["fleets"].items()]))
    write_json(args, figures)


if __name__ == "__main__":
    main()
