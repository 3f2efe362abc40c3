"""Training metrics: one JSON object per line in ``metrics.jsonl``, and a PNG of the curves.

Records carry ``kind`` (``train``: losses and timings averaged since the previous train record;
``val``: the unsupervised validation scores; ``labels``: an SGP labelling round), ``step`` and
``epoch``. On resume the records past the checkpoint's step are dropped, so the file reads as one
run.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np


def _clean(v: Any) -> Any:
    # JSON has no NaN / inf; null keeps the line valid for every reader.
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if hasattr(v, "item"):
        return _clean(v.item())
    return v


class MetricsLog:
    """Append-only JSONL metrics file (``enabled=False``: writes nothing, as on ranks > 0)."""

    def __init__(self, path: str | Path, enabled: bool = True) -> None:
        self.path, self.enabled = Path(path), enabled
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def write(self, record: dict[str, Any]) -> None:
        """Append one record (flushed at once, so a killed run keeps its log)."""
        if not self.enabled:
            return
        with self.path.open("a") as f:
            f.write(json.dumps({k: _clean(v) for k, v in record.items()}) + "\n")

    def read(self) -> list[dict[str, Any]]:
        """All records (an absent file reads as none)."""
        if not self.path.is_file():
            return []
        return [json.loads(line) for line in self.path.read_text().splitlines() if line.strip()]

    def truncate_after(self, step: int) -> None:
        """Drop records with ``step`` greater than ``step`` (a resumed run rewrites them)."""
        if not self.enabled:
            return
        keep = [r for r in self.read() if r.get("step", 0) <= step]
        tmp = self.path.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in keep))
        tmp.replace(self.path)


def plot_curves(records: list[dict[str, Any]], png_path: str | Path) -> Path | None:
    """Loss and validation FMR / inlier ratio against step; None when there is nothing to draw."""
    train = [r for r in records if r.get("kind") == "train" and r.get("loss") is not None]
    val = [r for r in records if r.get("kind") == "val"]
    if not train and not val:
        return None
    import matplotlib

    matplotlib.use("Agg")  # headless: training runs on servers and in nodes
    import matplotlib.pyplot as plt

    fig, (ax_l, ax_v) = plt.subplots(1, 2, figsize=(10, 3.8))
    if train:
        steps = [r["step"] for r in train]
        ax_l.plot(steps, [r["loss"] for r in train], "-o", ms=3, label="loss")
        ax_l.plot(steps, [r.get("pos_loss") for r in train], "--", label="positive")
        ax_l.plot(steps, [r.get("neg_loss") for r in train], ":", label="negative")
        ax_l.legend()
    ax_l.set_xlabel("step")
    ax_l.set_title("hardest-contrastive loss")
    if val:
        steps = [r["step"] for r in val]
        ax_v.plot(steps, [r.get("val_fmr") for r in val], "-o", ms=3, label="FMR (unsupervised)")
        ax_v.plot(steps, [r.get("val_inlier_ratio") for r in val], "-s", ms=3, label="inlier ratio")
        ax_v.set_ylim(0, 1.02)
        ax_v.legend()
    ax_v.set_xlabel("step")
    ax_v.set_title("validation (no ground truth)")
    fig.tight_layout()
    png_path = Path(png_path)
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
    return png_path


class StepStats:
    """Values (loss, counts) and stage times (s) of one training step."""

    def __init__(self) -> None:
        self.values: dict[str, float] = {}
        self.times: dict[str, float] = {}

    @contextmanager
    def timer(self, stage: str) -> Iterator[None]:
        """Add the wall time of the block to ``times[stage]``."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.times[stage] = self.times.get(stage, 0.0) + time.perf_counter() - t0

    def add_registrations(self, regs: Sequence[Any]) -> None:
        """Split the teacher's time into network / matching / solver, from the Registrar's
        timings."""
        for key, stage in (
            ("network", "teacher_net"),
            ("matching", "teacher_nn"),
            ("solver", "teacher_ransac"),
        ):
            self.times[stage] = self.times.get(stage, 0.0) + sum(
                getattr(r, "timings", {}).get(key, 0.0) for r in regs
            )

    def record_labels(
        self,
        candidates: Sequence[Any],
        labels: Sequence[Any],
        positives: Sequence[Any],
        views: bool = False,
    ) -> None:
        """Label statistics: the usable fraction of the ``candidates`` the label source labelled
        (``views``: also ``preferred_labels``, the fraction usable and first choices by the
        teacher's views); the inlier ratio and positives per pair of the ``labels`` kept for the
        student."""
        self.values["usable_labels"] = float(np.mean([lab.usable for lab in candidates]))
        if views and candidates:
            self.values["preferred_labels"] = float(
                np.mean([lab.usable and lab.preferred for lab in candidates])
            )
        if labels:
            self.values["label_inlier_ratio"] = float(np.mean([lab.inlier_ratio for lab in labels]))
            self.values["positives_per_pair"] = float(np.mean([len(p) for p in positives]))


class Window:
    """Means of step statistics since the last flush, and stage-time means over the whole fit."""

    def __init__(self) -> None:
        self._sums: dict[str, float] = {}
        self._counts: dict[str, int] = {}
        self._time_sums: dict[str, float] = {}
        self._steps = 0

    def add(self, stats: StepStats) -> None:
        items = list(stats.values.items()) + [(f"t_{k}", v) for k, v in stats.times.items()]
        for k, v in items:
            if v is None or (isinstance(v, float) and not math.isfinite(v)):
                continue
            self._sums[k] = self._sums.get(k, 0.0) + float(v)
            self._counts[k] = self._counts.get(k, 0) + 1
        for k, v in stats.times.items():
            self._time_sums[k] = self._time_sums.get(k, 0.0) + v
        self._steps += 1

    def flush(self) -> dict[str, float]:
        """Means since the last flush (empty when no step was added), then reset them."""
        out = {k: self._sums[k] / self._counts[k] for k in self._sums}
        if out:
            out["steps_in_window"] = max(self._counts.values())
        self._sums, self._counts = {}, {}
        return out

    def total_means(self) -> dict[str, float]:
        """Mean seconds per step of every stage over all steps added."""
        return {k: v / max(self._steps, 1) for k, v in self._time_sums.items()}
