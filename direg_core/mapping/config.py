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

    # Odometry edges between scans this many apart. Each registration's heading error is its own
    # (0.21 deg at gap 1, 0.39 at gap 8), so a chain of short edges drifts and a long one measures
    # the drift: 1-2-4-6-8 took the simulated fleets' maps from 0.59 to 0.37 m ATE (6 drives) and
    # 0.63 to 0.50 m (24), with 1.6x the pairs to register; longer gaps overlap too little
    # (docs/RESULTS.md, 2026-12-24). Their slides pass the gate below; the Cauchy kernel drops them.
    odometry_gaps: list[int] = field(default_factory=lambda: [1, 2, 4, 6, 8])
    # An odometry edge is dropped when it departs from the GNSS motion by more than this many
    # metres times sqrt(gap): that motion is good to ~0.5 m per step, slides are 3-16 m.
    odometry_gate_m: float = 2.0
    # ... and when its heading change departs from the GNSS one by more than this many degrees
    # times sqrt(gap): that change is good to ~1-4 deg over 1-8 scans (the walk's correlation
    # time is 20 s), and RANSAC's wrong odometry poses are mostly turned by 90-180 deg. On the
    # simulated fleets it dropped 436 and 1,834 edges and took the largest error of the 6- and
    # 24-drive maps from 2.7 to 1.3 m and 2.4 to 1.5 m, RMSE unchanged (docs/RESULTS.md,
    # 2026-12-24, ninth). 2 deg dropped good edges too (24 drives: 0.25 -> 0.26 m).
    odometry_gate_deg: float = 3.0
    # A cross-drive edge is dropped when RANSAC found a rival pose with this fraction of its
    # support, or when the target -> source registration disagrees by this much (m): together
    # they keep 3,319 of 4,437 good edges and 74 of 1,004 wrong ones on the default fleet.
    max_ambiguity: float = 0.8
    max_cycle_error_m: float = 0.5
    # With align.views > 1: a cross-drive edge is dropped when more of its views than this do
    # not agree with its pose. On 500 held-out pairs with 3 views, 1 % of the poses all three
    # agree on were slides, 14 % of those two agreed on, 29 % of those one view found. With 1
    # here a 30 %-slid draw bent the 6-drive map to 0.82 m; with 0 the worst was 0.31 m.
    max_disagreeing_views: int = 0
    # Drives in opposite directions: a forward radar sees the road ahead, so each scan is also
    # paired with other drives' scans that face it from this far ahead (within data.mining's
    # radius, heading and pairs per scan); without them the two directions of a road are tied
    # only by GNSS. 50-70 m registered best on the default fleet (docs/MAPPING.md); 0: none.
    facing_ahead_m: float = 60.0
    # Where a drive's gap-1 edge is missing, its GNSS motion bridges the step with this sigma,
    # so that no drive falls apart into pieces that only GNSS places.
    bridge_sigma_m: float = 0.5
    bridge_sigma_deg: float = 1.0
    # The receiver's error model: a constant bias per drive plus a first-order Gauss-Markov walk
    # (1 sigma per axis; correlation time). Defaults: the simulated consumer receiver
    # (direg_core/sim/config.py: GnssConfig); set them from the receiver's data sheet on real
    # drives (bias: the repeatability between days; walk: the error over one drive).
    gnss_bias_m: float = 1.5
    gnss_walk_m: float = 2.5
    gnss_tau_s: float = 30.0
    gnss_bias_deg: float = 2.0
    gnss_walk_deg: float = 3.0
    gnss_heading_tau_s: float = 20.0
    # independent: one prior per fix, with the model's total sigma inflated by
    # sqrt(2 tau / scan period) so that the fixes within tau count as one (graph.g2o carries
    # these priors). gauss_markov: the model's exact factors (a bias per drive and a chain over
    # its fixes, direg_core/mapping/gnss.py): better where odometry is loose (24 drives: 0.67
    # against 0.77 m ATE) but worse on the default fleet (0.87 against 0.65 m), and its solve is
    # 25-100x slower (docs/RESULTS.md, 2026-12-20).
    gnss_model: Literal["independent", "gauss_markov"] = "independent"
    # A factor on the independent fixes' inflated sigma (graph.g2o's priors too; 1: the inflation
    # alone). The ties bind the drives to each other, and only GNSS holds the bundle's shape. With
    # the edges of a scan registered in its own frame, 0.7 gave the better map on both simulated
    # fleets (ATE 0.415 -> 0.400 m on 6 drives, 0.247 -> 0.220 m on 24, against 0.5). The
    # 6-drive map is worse on either side (1.0: 0.425 m), and the 24-drive map, with more ties,
    # goes on improving to 1.2 (0.179 m) (docs/RESULTS.md, 2026-12-24, ninth).
    gnss_prior_scale: float = 0.7
    # Added to every registration edge's covariance (x, y; heading): the inlier covariance only
    # knows the points' scatter (a few cm), not the model's error (a good pose is within ~0.2 m).
    model_sigma_m: float = 0.1
    model_sigma_deg: float = 0.3
    # Cauchy: its influence falls to zero for large residuals, so a registration that slid 4-20 m
    # along a guardrail stops pulling; Huber's stays constant and bends the map (measured,
    # docs/MAPPING.md). The width is in sigmas of the edge's (whitened) error: 3 let 30 % slid
    # ties drag a stretch into a wrong minimum (6 drives: 0.43 -> 1.12 m); 1.5 held every case
    # tried (<= 1.4x clean) and made the clean maps no worse (docs/RESULTS.md, 2026-12-24).
    robust_kernel: Literal["cauchy", "huber", "none"] = "cauchy"
    kernel_width: float = 1.5
    max_iterations: int = 100
    # RANSAC's position prior (ransac.prior_sigma_m) for consecutive scans of one drive: their
    # GNSS motion is good to ~0.5 m, so slides by a guardrail post (3-4 m) cost more than there.
    odometry_prior_sigma_m: float = 1.0
    # Point-to-point ICP after RANSAC on consecutive scans of a drive, pairing points within this
    # distance (m; 0: off). One voxel: on the default fleet it cut the odometry edges' median
    # error from 8 to 5 cm and the map's median ATE from 0.55 to 0.42 m. On cross-drive pairs it
    # made the map worse (0.73 m RMSE against 0.65) although each edge's error fell
    # (docs/MAPPING.md), so they keep RANSAC's pose.
    odometry_icp_m: float = 0.5
    # registrar.views for the cross-drive and facing pairs, and for the odometry pairs: each
    # source also turned by 360/views deg steps, the mean of the poses most views agree on kept.
    # With max_disagreeing_views 0, 3 took the 6-drive map from 0.40 to 0.31 m ATE (held out
    # 0.28 -> 0.19) and the 24-drive one from 0.22 to 0.26 m (held out 0.22 -> 0.20, worst drive
    # 0.41 -> 0.39) at 1.9x the registration time (docs/RESULTS.md, 2026-12-25, later).
    views: int = 3
    odometry_views: int = 3
    # Also register each pair target -> source for ``max_cycle_error_m`` (aliased poses rarely
    # come out the same both ways); costs a second RANSAC per pair.
    check_cycle: bool = True
    # report.md and align.json list each drive's stretches at least this long (m) that no trusted
    # cross-drive or facing edge ties to another drive: the map's largest errors lie there.
    report_untied_m: float = 50.0
    # Registration worker processes (one thread each); 0: one per available core.
    workers: int = 0
    batch_pairs: int = 16  # pairs per batched network forward (and per progress-bar tick)
