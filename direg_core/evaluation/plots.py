"""Figures a person would rather look at than read: training curves, tracks, example pairs."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def read_jsonl(path: Path) -> list[dict]:
    """Rows of a JSON-lines metrics log (missing file: no rows)."""
    if not Path(path).is_file():
        return []
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def plot_run_comparison(
    logs: Mapping[str, Path], key: str, out_png: Path, title: str, ylabel: str | None = None
) -> Path:
    """One line per run of ``key`` against training step, from each run's metrics.jsonl."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for label, path in logs.items():
        rows = [r for r in read_jsonl(path) if key in r]
        if rows:
            ax.plot(
                [r["step"] for r in rows], [r[key] for r in rows], marker="o", ms=3, label=label
            )
    ax.set_xlabel("training step")
    ax.set_ylabel(ylabel or key)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return out_png


def plot_track_errors(tracks: Mapping[str, Mapping[str, Any]], out_png: Path, title: str) -> Path:
    """One row per drive: the paths, the position error against GT along the drive, and each
    step's relative translation error (log scale). ``tracks[drive]``: "GT", "GNSS", "direg" (N, 2),
    "distance_m" (N,), "error_gnss_m" / "error_direg_m" (N,), "step_error_*_m" (N - 1,)."""
    colours = {"GT": "k", "GNSS": "tab:orange", "direg": "tab:blue"}
    n = max(1, len(tracks))
    fig, axes = plt.subplots(n, 3, figsize=(16, 4.6 * n), squeeze=False)
    for row, (drive, t) in zip(axes, tracks.items()):
        ax = row[0]
        for kind in ("GT", "GNSS", "direg"):
            ax.plot(
                t[kind][:, 0],
                t[kind][:, 1],
                color=colours[kind],
                label=kind,
                lw=1.8 if kind == "GT" else 1.1,
                ls="--" if kind == "GNSS" else "-",
            )
        ax.set_aspect("equal", adjustable="datalim")
        ax.set(title=f"{drive}: paths", xlabel="x [m]", ylabel="y [m]")
        ax = row[1]
        d = t["distance_m"]
        for kind in ("GNSS", "direg"):
            ax.plot(d, t[f"error_{kind.lower()}_m"], color=colours[kind], label=kind)
        ax.set(
            title="position error against GT",
            xlabel="distance along the drive [m]",
            ylabel="error [m]",
        )
        ax = row[2]
        mid = 0.5 * (d[1:] + d[:-1])
        for kind in ("GNSS", "direg"):
            e = np.maximum(t[f"step_error_{kind.lower()}_m"], 1e-3)  # log axis: floor at 1 mm
            ax.semilogy(
                mid,
                e,
                color=colours[kind],
                marker=".",
                ms=3,
                lw=0.8,
                label=f"{kind} (median {np.median(e):.2f} m)",
            )
        ax.set(
            title="relative pose error per step (keyframe to keyframe)",
            xlabel="distance along the drive [m]",
            ylabel="translation error [m]",
        )
        for ax in row:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def plot_example_pairs(examples: Sequence[dict], out_png: Path) -> Path:
    """Rows of (before, after) panels.

    Each example: ``source`` (N,2) in the prior frame, ``target`` (M,2), ``T`` correction 4x4,
    ``src_inl`` / ``tgt_inl`` (K,2) inlier correspondence endpoints (prior frame), ``title``.
    """
    n = len(examples)
    fig, axes = plt.subplots(n, 2, figsize=(10, 4.2 * n), squeeze=False)
    for row, ex in zip(axes, examples):
        T = ex["T"]
        moved = ex["source"] @ T[:2, :2].T + T[:2, 3]
        for ax, src, label in ((row[0], ex["source"], "before (prior)"), (row[1], moved, "after")):
            ax.scatter(ex["target"][:, 0], ex["target"][:, 1], s=3, c="tab:gray", label="target")
            ax.scatter(src[:, 0], src[:, 1], s=3, c="tab:red", label="source")
            ax.set_aspect("equal")
            ax.set_title(f"{ex['title']}\n{label}", fontsize=8)
        si = ex["src_inl"] @ T[:2, :2].T + T[:2, 3]
        segs = np.stack([si, ex["tgt_inl"]], axis=1)
        for s in segs[:200]:
            row[1].plot(s[:, 0], s[:, 1], c="tab:green", lw=0.6)
        row[1].scatter(
            ex["tgt_inl"][:, 0],
            ex["tgt_inl"][:, 1],
            s=40,
            facecolors="none",
            edgecolors="tab:green",
            label=f"inliers ({len(segs)})",
        )
        row[1].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png
