"""Options of ``direg align`` (the ``align:`` section of the configuration)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass
class AlignConfig:
    """The pose graph: which pairs become edges, how much each is trusted, how it is solved.

    Cross-drive pairs are mined by ``data.mining`` (radius, heading, pairs per scan), over the
    whole fleet (no tiles); scans ``gap`` apart in a drive give the odometry edges.
    The defaults were chosen on the default simulated fleet (docs/MAPPING.md).
    """

    # Odometry edges between scans this many apart: gap 2 stiffens a drive's heading (a gap-1
    # chain drifts by its 0.26 deg per step); gap 4's slides of 3-4 m pass the gate below and
    # made the default fleet's map worse (ATE 1.67 m with it, 1.57 m without).
    odometry_gaps: list[int] = field(default_factory=lambda: [1, 2])
    # An odometry edge is dropped when it departs from the GNSS motion by more than this many
    # metres times sqrt(gap): that motion is good to ~0.5 m per step, slides are 3-16 m.
    odometry_gate_m: float = 2.0
    # A cross-drive edge is dropped when RANSAC found a rival pose with this fraction of its
    # support, or when the target -> source registration disagrees by this much (m): together
    # they keep 3,319 of 4,437 good edges and 74 of 1,004 wrong ones on the default fleet.
    max_ambiguity: float = 0.8
    max_cycle_error_m: float = 0.5
    # Where a drive's gap-1 edge is missing, its GNSS motion bridges the step with this sigma,
    # so that no drive falls apart into pieces that only GNSS places.
    bridge_sigma_m: float = 0.5
    bridge_sigma_deg: float = 1.0
    # GNSS fix of every scan as a prior, 1 sigma per axis and in heading. Defaults: the simulated
    # consumer receiver (bias 1.5 m and walk 2.5 m: sqrt(1.5^2 + 2.5^2) = 2.9 m; 2 and 3 deg:
    # 3.6 deg); set them from the receiver's covariance on real drives.
    gnss_sigma_m: float = 2.9
    gnss_sigma_deg: float = 3.6
    # The receiver's errors are correlated over this time (s), so the fixes of one such window
    # are one measurement, not many: each fix's sigma is inflated by sqrt(2 tau / scan period).
    # 0: independent fixes. Without it the fixes bend the drives by their slow wander.
    gnss_correlation_s: float = 30.0
    # Added to every registration edge's covariance (x, y; heading): the inlier covariance only
    # knows the points' scatter (a few cm), not the model's error (a good pose is within ~0.2 m).
    model_sigma_m: float = 0.1
    model_sigma_deg: float = 0.3
    # Cauchy: its influence falls to zero for large residuals, so a registration that slid 4-20 m
    # along a guardrail stops pulling; Huber's stays constant and bends the map (measured,
    # docs/MAPPING.md). The width is in sigmas of the edge's (whitened) error.
    robust_kernel: Literal["cauchy", "huber", "none"] = "cauchy"
    kernel_width: float = 3.0
    max_iterations: int = 100
    # RANSAC's position prior (ransac.prior_sigma_m) for consecutive scans of one drive: their
    # GNSS motion is good to ~0.5 m, so slides by a guardrail post (3-4 m) cost more than there.
    odometry_prior_sigma_m: float = 1.0
    # Also register each pair target -> source for ``max_cycle_error_m`` (aliased poses rarely
    # come out the same both ways); costs a second RANSAC per pair.
    check_cycle: bool = True
    # Registration worker processes (one thread each); 0: one per available core.
    workers: int = 0
    batch_pairs: int = 16  # pairs per batched network forward (and per progress-bar tick)
