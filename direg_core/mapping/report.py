"""What ``direg align`` writes: the corrected trajectories (TUM), the vertex table, the figures
(``align.json``, ``report.md``) and a plot; errors against ground truth where the store has it."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from direg_core.config import PairMiningConfig
from direg_core.evaluation.trajectory import align_se2, ate, write_tum
from direg_core.io.mining import SPLITS, tile_splits
from direg_core.mapping.coverage import tied_scans, untied_stretches
from direg_core.mapping.graph import EDGE_KINDS
from direg_core.store.scan_store import write_json

if TYPE_CHECKING:
    from direg_core.mapping.align import AlignResult, Fleet

TRAJECTORIES = ("gnss", "odometry", "optimised")


def trajectories(result: AlignResult) -> dict[str, np.ndarray]:
    return {
        "gnss": result.graph.prior,
        "odometry": result.chain,
        "optimised": result.solution.poses,
    }


def trajectory_errors(
    poses: dict[str, np.ndarray], fleet: Fleet, mining: PairMiningConfig
) -> dict[str, Any]:
    """Per trajectory: ATE over the whole fleet and over the held-out (test) tiles, each after one
    SE(2) alignment of all its scans to the ground truth (evo's ``--align``), the RMSE without
    alignment, and each drive's RMSE in the fleet alignment. Empty without ground truth."""
    known = np.isfinite(fleet.gt[:, 0])
    if not known.any():
        return {}
    split, _ = tile_splits(fleet.table.place, mining)
    held_out = known & (split == SPLITS.index("test"))
    gt = fleet.gt[:, :2]
    out: dict[str, Any] = {}
    for name, p in poses.items():
        err = aligned_errors(p, fleet)
        drives = {
            fleet.table.drive_names[d]: float(
                np.sqrt(np.mean(err[known & (fleet.table.drive == d)] ** 2))
            )
            for d in np.unique(fleet.table.drive[known])
        }
        out[name] = {
            "fleet": ate(p[known], gt[known]),
            "held_out": ate(p[held_out], gt[held_out]) if held_out.sum() >= 2 else {},
            "unaligned_rmse": float(np.sqrt(np.mean(np.sum((p[known, :2] - gt[known]) ** 2, 1)))),
            "drives": drives,
            "scans": int(known.sum()),
            "held_out_scans": int(held_out.sum()),
        }
    return out


def aligned_errors(poses: np.ndarray, fleet: Fleet) -> np.ndarray:
    """(n,) each scan's position error (m) after one SE(2) alignment of all scans with ground
    truth to it; NaN where there is none."""
    known = np.isfinite(fleet.gt[:, 0])
    T = align_se2(poses[known, :2], fleet.gt[known, :2])
    return np.linalg.norm(poses[:, :2] @ T[:2, :2].T + T[:2, 3] - fleet.gt[:, :2], axis=1)


def untied(
    result: AlignResult, fleet: Fleet, poses: dict[str, np.ndarray], min_length_m: float
) -> dict[str, Any]:
    """The stretches tied to no other drive (``coverage``), with each one's GNSS and optimised
    RMSE where ground truth is known."""
    g = result.graph
    tied = tied_scans(g, result.solution.edge_weight)
    stretches = untied_stretches(g, tied, poses["optimised"], min_length_m)
    known = np.isfinite(fleet.gt[:, 0])
    errs = {k: aligned_errors(poses[k], fleet) for k in ("gnss", "optimised") if known.any()}
    for s in stretches:
        rows = s.pop("rows")
        rows = rows[known[rows]]
        for k, e in errs.items():
            s[f"{k}_rmse_m"] = float(np.sqrt(np.mean(e[rows] ** 2))) if len(rows) else None
    return {
        "min_length_m": min_length_m,
        "tied_scans": int(tied.sum()),
        "scans_in_stretches": int(sum(s["scans"] for s in stretches)),
        "stretches": stretches,
    }


def write_outputs(
    result: AlignResult,
    fleet: Fleet,
    out: Path,
    mining: PairMiningConfig,
    untied_min_m: float,
) -> dict[str, Any]:
    g = result.graph
    poses = trajectories(result)
    for name, p in poses.items():
        for d, drive in enumerate(g.drive_names):
            sel = np.flatnonzero(g.drive == d)
            sel = sel[np.argsort(g.index[sel])]
            if len(sel):
                write_tum(out / "trajectories" / name / f"{drive}.tum", g.stamp[sel], p[sel])
    with (out / "vertices.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["vertex", "drive", "index", "stamp_ns"])
        for k in range(len(g)):
            w.writerow([k + 1, g.drive_names[g.drive[k]], int(g.index[k]), int(g.stamp[k])])
    errors = trajectory_errors(poses, fleet, mining)
    summary = {
        "scans": len(g),
        "drives": len(g.drive_names),
        "edges": edge_counts(result),
        "solver": {
            "iterations": result.solution.iterations,
            "error_initial": result.solution.error_initial,
            "error_final": result.solution.error_final,
        },
        "timings_s": result.timings,
        "errors": errors,
        "untied": untied(result, fleet, poses, untied_min_m),
    }
    write_json(out / "align.json", summary)
    png = plot_trajectories(poses, fleet, out / "trajectories.png")
    (out / "report.md").write_text(report_markdown(summary, png.name))
    return summary


def _f(x: Any) -> str:
    return "–" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.2f}"


def report_markdown(summary: dict[str, Any], png: str) -> str:
    e = summary["edges"]
    lines = [
        "# direg align",
        "",
        f"{summary['drives']} drives, {summary['scans']} scans. Edges: "
        f"{e['odometry']['edges']} of {e['odometry']['pairs']} odometry pairs, "
        f"{e['cross_drive']['edges']} of {e['cross_drive']['pairs']} cross-drive pairs, "
        f"{e['facing']['edges']} of {e['facing']['pairs']} facing pairs (opposite directions), "
        f"{e['gnss_step']['edges']} GNSS steps bridging unregistered consecutive scans; "
        f"{e['down_weighted']} edges down-weighted below 0.1 by the robust kernel. "
        f"Registration {summary['timings_s']['register_s']:.1f} s, "
        f"solve {summary['timings_s']['solve_s']:.2f} s "
        f"({summary['solver']['iterations']} iterations).",
        "",
    ]
    errors = summary["errors"]
    if not errors:
        lines.append("No ground truth in the store: no trajectory errors.")
    else:
        lines += [
            "Absolute trajectory error (m) after one SE(2) alignment of the whole fleet to the "
            "ground truth (as `evo_ape --align`); held out: the scans in test tiles.",
            "",
            "| trajectory | RMSE | median | max | held-out RMSE | unaligned RMSE "
            "| worst drive RMSE |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, r in errors.items():
            lines.append(
                f"| {name} | {_f(r['fleet']['rmse'])} | {_f(r['fleet']['median'])} | "
                f"{_f(r['fleet']['max'])} | {_f(r['held_out'].get('rmse'))} | "
                f"{_f(r['unaligned_rmse'])} | {_f(max(r['drives'].values()))} |"
            )
    lines += ["", *_untied_markdown(summary["untied"], summary["scans"])]
    lines += [
        "",
        "Pairs left out: "
        + (", ".join(f"{v} {k}" for k, v in sorted(e["left_out"].items())) or "none")
        + ".",
        "",
    ]
    lines += [f"![trajectories]({png})", ""]
    return "\n".join(lines)


# report.md lists the longest stretches; align.json has them all.
_STRETCHES_LISTED = 10


def _untied_markdown(u: dict[str, Any], scans: int) -> list[str]:
    st = u["stretches"]
    head = (
        f"{u['tied_scans']} of {scans} scans are tied to another drive by a trusted "
        "cross-drive or facing edge. "
    )
    if not st:
        return [head + f"No drive has an untied stretch of {u['min_length_m']:.0f} m or more."]
    lines = [
        head + f"{len(st)} stretches of {u['min_length_m']:.0f} m or more "
        f"({u['scans_in_stretches']} scans) are tied to no other drive: only the drive's own "
        "odometry, from the tied scans at either end, and its GNSS place them, so the error "
        "grows along them (all of them in `align.json`).",
        "",
    ]
    gt = any(s.get("optimised_rmse_m") is not None for s in st)
    cols = "| drive | scan indices | length (m) |" + (" GNSS RMSE | optimised RMSE |" if gt else "")
    lines += [cols, "|" + "---|" * (cols.count("|") - 1)]
    for s in st[:_STRETCHES_LISTED]:
        row = f"| {s['drive']} | {s['first_index']}–{s['last_index']} | {s['length_m']:.0f} |"
        if gt:
            row += f" {_f(s.get('gnss_rmse_m'))} | {_f(s.get('optimised_rmse_m'))} |"
        lines.append(row)
    return lines


def plot_trajectories(poses: dict[str, np.ndarray], fleet: Fleet, png: Path) -> Path:
    """Map view (GNSS, optimised, ground truth), a 120 m close-up where GNSS is worst, and each
    scan's position error along the drives."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = fleet.table
    known = np.isfinite(fleet.gt[:, 0])
    panels = 3 if known.any() else 1
    fig, axes = plt.subplots(1, panels, figsize=(6.5 * panels, 6), squeeze=False)
    worst = (
        int(np.nanargmax(np.linalg.norm(poses["gnss"][:, :2] - fleet.gt[:, :2], axis=1)))
        if known.any()
        else 0
    )
    for ax, close in zip(axes[0, :2], (False, True), strict=False):
        for d in np.unique(t.drive):
            sel = np.flatnonzero(t.drive == d)
            sel = sel[np.argsort(t.index[sel])]
            first = d == t.drive.min()
            ax.plot(
                *poses["gnss"][sel, :2].T, ":", color="0.5", lw=0.8, label="GNSS" if first else None
            )
            ax.plot(*poses["optimised"][sel, :2].T, "-", lw=1.0, label=t.drive_names[d])
            if known.any():
                ax.plot(
                    *fleet.gt[sel, :2].T,
                    "-",
                    color="k",
                    lw=0.4,
                    label="ground truth" if first else None,
                )
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        if close:
            cx, cy = fleet.gt[worst, :2]
            ax.set_xlim(cx - 60, cx + 60)
            ax.set_ylim(cy - 60, cy + 60)
            ax.set_title("close-up where GNSS is worst")
        else:
            ax.set_title("trajectories (map frame)")
            ax.legend(fontsize=7, loc="best")
    if known.any():
        ax = axes[0, 2]
        for name, style in (("gnss", ":"), ("odometry", "--"), ("optimised", "-")):
            p = poses[name]
            T = align_se2(p[known, :2], fleet.gt[known, :2])
            err = np.linalg.norm(p[:, :2] @ T[:2, :2].T + T[:2, 3] - fleet.gt[:, :2], axis=1)
            ax.plot(np.flatnonzero(known), err[known], style, lw=0.8, label=name)
        ax.set_yscale("log")
        ax.set_xlabel("scan (drives one after another)")
        ax.set_ylabel("position error after alignment (m)")
        ax.set_title("errors against ground truth")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return png


def edge_counts(result: AlignResult) -> dict[str, Any]:
    """Pairs tried and edges kept per kind, why the others were left out, and how many edges the
    robust kernel down-weighted below 0.1 at the solution."""
    g = result.graph
    counts: dict[str, Any] = {}
    for code, name in enumerate(EDGE_KINDS):
        counts[name] = {
            "pairs": int((result.kinds == code).sum()),
            "edges": int((g.kind == code).sum()),
        }
    counts["left_out"] = dict(result.dropped)
    counts["down_weighted"] = int((result.solution.edge_weight < 0.1).sum())
    return counts


def report_line(summary: dict[str, Any], out: Path) -> str:
    """One line for the terminal from ``align.json``'s figures: edges kept and, with ground
    truth, GNSS against optimised ATE."""
    c = summary["edges"]
    line = (
        f"direg align: {summary['scans']} scans, "
        f"{c['odometry']['edges']} odometry + {c['cross_drive']['edges']} cross-drive + "
        f"{c['facing']['edges']} facing edges + "
        f"{c['gnss_step']['edges']} GNSS steps ({c['down_weighted']} down-weighted)"
    )
    errors = summary.get("errors", {})
    if errors:
        g, o = errors["gnss"]["fleet"]["rmse"], errors["optimised"]["fleet"]["rmse"]
        line += f"; ATE RMSE {g:.2f} m (GNSS) -> {o:.2f} m (optimised)"
    return line + f"; see {out / 'report.md'}"
