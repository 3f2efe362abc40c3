"""Figures a person would rather look at than read: training curves, tracks, example pairs."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def read_jsonl(path: Path) -> list[dict]:
    """Rows of a JSON-lines metrics log (missing file: no rows)."""
    if not Path(path).is_file():
        return []
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def plot_run_comparison(logs: Mapping[str, Path], key: str, out_png: Path, title: str,
                ylabel: str | None = None) -> Path:
    """One line per run of ``key`` against training step, from each run's metrics.jsonl."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for label, path in logs.items():
        rows = [r for r in read_jsonl(path) if key in r]
        if rows:
            ax.plot([r["step"] for r in rows], [r[key] for r in rows], marker="o", ms=3, label=label)
    ax.set_xlabel("training step")
    ax.set_ylabel(ylabel or key)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return out_png


def plot_tracks(tracks: Mapping[str, Mapping[str, np.ndarray]], out_png: Path, title: str) -> Path:
    """One panel per drive: ``{drive: {"GT": (N,2), "GNSS": (N,2), "direg": (N,2)}}``."""
    # GNSS drawn last (dashed, on top): where direg falls back to the coarse motion they coincide
    styles = {"GT": dict(color="k", lw=1.8, zorder=1), "direg": dict(color="tab:blue", lw=1.4,
              marker=".", ms=3, zorder=2), "GNSS": dict(color="tab:orange", lw=1.0, ls="--", zorder=3)}
    n = max(1, len(tracks))
    fig, axes = plt.subplots(1, n, figsize=(5.5 * n, 5.0), squeeze=False)
    for ax, (drive, kinds) in zip(axes[0], tracks.items()):
        for kind, xy in kinds.items():
            ax.plot(xy[:, 0], xy[:, 1], label=kind, **styles.get(kind, {}))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(drive, fontsize=9)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out_png, dpi=120)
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
        row[1].scatter(ex["tgt_inl"][:, 0], ex["tgt_inl"][:, 1], s=40, facecolors="none",
                       edgecolors="tab:green", label=f"inliers ({len(segs)})")
        row[1].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png
