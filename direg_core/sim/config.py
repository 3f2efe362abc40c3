"""Schema of the radar simulator's options (owned by direg_core.sim; defaults live here only)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SimConfig:
    """World, fleet and sensor options of ``direg simulate``. (Placeholder: sim issue fills it.)"""

    seed: int = 0
