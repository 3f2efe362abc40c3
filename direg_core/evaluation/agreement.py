"""Forward-backward agreement: a registration score that needs no ground truth.

Each pair is registered source -> target and target -> source (the same features, matched the
other way: ``Registrar.register_many(check_cycle=True)``); a pair *agrees* when the two corrections
compose to within ``max_m`` / ``max_deg`` of the identity. A wrong pose rarely comes out the same
both ways, so the share of agreeing pairs on unlabeled validation pairs tracks the test RR. The
same measure chose ``matching.top_k`` for the radar protocol, and it ranks whole training runs
(rival weights, schedules) as their test RR does, where the validation FMR under the teacher's own
poses does not (measured in ``python -m bench.accuracy.selection``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from direg_core.cloud import ScanPair
from direg_core.errors import DiregInputError
from direg_core.registrar import Registrar, Registration


def agrees(reg: Registration, max_m: float, max_deg: float) -> bool:
    """True when a checked registration succeeded and its cycle error is within both bounds;
    an unchecked (NaN) or failed registration does not agree."""
    if not (max_m > 0 and max_deg > 0):
        raise DiregInputError(
            f"agreement bounds must be > 0, got max_m={max_m!r}, max_deg={max_deg!r}"
        )
    if not reg.ok or math.isnan(reg.cycle_error_m) or math.isnan(reg.cycle_error_deg):
        return False
    return reg.cycle_error_m < max_m and reg.cycle_error_deg < max_deg


def forward_backward_agreement(
    registrar: Registrar, pairs: Sequence[ScanPair], max_m: float, max_deg: float
) -> float:
    """Share of ``pairs`` whose forward and backward registrations agree (``agrees``); uses no
    ``T_gt``. Empty ``pairs`` raise ``DiregInputError``."""
    if len(pairs) == 0:
        raise DiregInputError("forward_backward_agreement needs at least one pair")
    ok = [agrees(registrar.register_many([p], check_cycle=True)[0], max_m, max_deg) for p in pairs]
    return float(np.mean(ok))
