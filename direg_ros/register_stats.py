"""register_node's counters, as /diagnostics reports them."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class RegisterStats:
    """Counts since start, the last registration's figures, and the recent runtimes."""

    scans_received: int = 0
    inputs_rejected: int = 0
    registrations_ok: int = 0
    registrations_failed: int = 0
    consecutive_failures: int = 0
    keyframe_resets: int = 0
    reloads_ok: int = 0
    reloads_failed: int = 0
    sync_dropped: int = 0
    last_inlier_ratio: float = 0.0
    last_num_inliers: int = 0
    last_runtime_s: float = 0.0
    # bounded: the median is over the recent past, and a node runs for days
    runtimes_s: deque[float] = field(default_factory=lambda: deque(maxlen=200))

    def runtime_p50(self) -> float:
        return float(np.median(self.runtimes_s)) if self.runtimes_s else 0.0

    def runtime_p95(self) -> float:
        return float(np.percentile(self.runtimes_s, 95)) if self.runtimes_s else 0.0

    def as_values(self) -> dict[str, Any]:
        """The diagnostic key/values of these counters."""
        return {
            "scans_received": self.scans_received,
            "inputs_rejected": self.inputs_rejected,
            "registrations_ok": self.registrations_ok,
            "registrations_failed": self.registrations_failed,
            "consecutive_failures": self.consecutive_failures,
            "keyframe_resets": self.keyframe_resets,
            "inlier_ratio": self.last_inlier_ratio,
            "num_inliers": self.last_num_inliers,
            "runtime_s": self.last_runtime_s,
            "runtime_p50_s": self.runtime_p50(),
            "runtime_p95_s": self.runtime_p95(),
            "reloads_ok": self.reloads_ok,
            "reloads_failed": self.reloads_failed,
            "sync_dropped": self.sync_dropped,
        }
