"""Cross-field checks of a ``DiregConfig`` that the dataclass schemas alone cannot express.

``load_config`` runs them on every config it builds; callers that edit a config afterwards (the
register node's gates) run them again. Each failure raises ``ConfigError`` naming the option.
"""

from __future__ import annotations

from direg_core.config import DiregConfig
from direg_core.errors import ConfigError


def validate(cfg: DiregConfig) -> None:
    """Cross-field checks that a schema alone cannot express."""
    v = cfg.voxel
    if v.voxel_size <= 0:
        raise ConfigError(f"voxel.voxel_size must be > 0, got {v.voxel_size}")
    n = len(v.feature_fields)
    if len(v.feature_offset) != n or len(v.feature_scale) != n:
        raise ConfigError(
            f"voxel.feature_offset and voxel.feature_scale need {n} entries, one per "
            f"voxel.feature_fields {v.feature_fields}"
        )
    if any(s == 0 for s in v.feature_scale):
        raise ConfigError("voxel.feature_scale entries must be non-zero")
    if cfg.ransac.iterations < 1:
        raise ConfigError("ransac.iterations must be >= 1")
    r = cfg.ransac
    t = cfg.train
    for k_name, k, f_name, fr in [
        ("matching.top_k", cfg.matching.top_k, "ransac.refine_thresholds", r.refine_thresholds),
        (
            "train.teacher_top_k",
            t.teacher_top_k,
            "train.teacher_refine_thresholds",
            t.teacher_refine_thresholds,
        ),
    ]:
        if k < 1:
            raise ConfigError(f"{k_name} must be >= 1 (1: nearest neighbour), got {k}")
        if not fr or any(not 0 < f <= 1 for f in fr):
            raise ConfigError(
                f"{f_name} must be one or more multiples of tau_1 in (0, 1], got {fr}"
            )
    if r.prior_sigma_m < 0:
        raise ConfigError("ransac.prior_sigma_m must be >= 0 (0: off)")
    if v.dim == 3 and r.prior_sigma_m > 0:
        raise ConfigError(
            "ransac.prior_sigma_m scores the 2-D RANSAC only; set it to 0 with voxel.dim=3"
        )
    if r.max_correction_m < 0 or r.max_correction_deg < 0:
        raise ConfigError("ransac.max_correction_m / max_correction_deg must be >= 0 (0: off)")
    if v.dim == 3 and (r.max_correction_m > 0 or r.max_correction_deg > 0):
        raise ConfigError(
            "ransac.max_correction_m / max_correction_deg gate the 2-D RANSAC only; "
            "set them to 0 with voxel.dim=3"
        )
    if r.distinct_m <= 0 or r.distinct_deg <= 0:
        raise ConfigError(
            f"ransac.distinct_m / distinct_deg must be > 0, got {r.distinct_m} / {r.distinct_deg}"
        )
    if r.num_rivals < 0:
        raise ConfigError(f"ransac.num_rivals must be >= 0 (0: none), got {r.num_rivals}")
    if cfg.train.rival_weight < 0:
        raise ConfigError(f"train.rival_weight must be >= 0, got {cfg.train.rival_weight}")
    if cfg.train.rival_negatives and r.num_rivals == 0:
        raise ConfigError(
            "train.rival_negatives needs ransac.num_rivals >= 1 (the rival poses "
            "whose pairs become negatives)"
        )
    if cfg.train.batch_size < 1:
        raise ConfigError("train.batch_size must be >= 1")
    if cfg.train.overlap_worker not in ("process", "thread"):
        raise ConfigError(
            f"train.overlap_worker must be 'process' or 'thread', got {cfg.train.overlap_worker!r}"
        )
    if cfg.train.label_pool < 1:
        raise ConfigError(f"train.label_pool must be >= 1 (1: no pool), got {cfg.train.label_pool}")
    if cfg.train.label_max_cycle_m < 0 or cfg.train.label_max_cycle_deg < 0:
        raise ConfigError("train.label_max_cycle_m / label_max_cycle_deg must be >= 0 (0: off)")
    if not 0 <= cfg.train.label_max_ambiguity <= 1:
        raise ConfigError(
            "train.label_max_ambiguity must be in [0, 1] (0: off), got "
            f"{cfg.train.label_max_ambiguity}"
        )
    if cfg.train.teacher_views < 1:
        raise ConfigError(
            f"train.teacher_views must be >= 1 (1: each source once), got {cfg.train.teacher_views}"
        )
    if cfg.train.label_max_disagreeing_views < 0:
        raise ConfigError(
            "train.label_max_disagreeing_views must be >= 0 (0: every view agrees), got "
            f"{cfg.train.label_max_disagreeing_views}"
        )
    if not 0 <= cfg.registrar.max_ambiguity <= 1:
        raise ConfigError(
            f"registrar.max_ambiguity must be in [0, 1] (0: off), got {cfg.registrar.max_ambiguity}"
        )
    if cfg.registrar.views < 1:
        raise ConfigError(
            f"registrar.views must be >= 1 (1: the source as it is), got {cfg.registrar.views}"
        )
    if not (cfg.registrar.view_agreement_m > 0 and cfg.registrar.view_agreement_deg > 0):
        raise ConfigError(
            "registrar.view_agreement_m / view_agreement_deg must be > 0, got "
            f"{cfg.registrar.view_agreement_m} / {cfg.registrar.view_agreement_deg}"
        )
    if cfg.registrar.max_ambiguity > 0 and v.dim == 3:
        raise ConfigError(
            "registrar.max_ambiguity needs the 2-D RANSAC (voxel.dim 2): open3d's "
            "3-D RANSAC does not report its rival hypotheses"
        )
    if cfg.train.rival_negatives and v.dim == 3:
        raise ConfigError(
            "train.rival_negatives needs the 2-D RANSAC (voxel.dim 2): open3d's "
            "3-D RANSAC does not report its rival hypotheses"
        )
    if cfg.train.label_max_ambiguity > 0 and v.dim == 3:
        raise ConfigError(
            "train.label_max_ambiguity needs the 2-D RANSAC (voxel.dim 2): open3d's "
            "3-D RANSAC does not report its rival hypotheses"
        )
    if not 0 <= cfg.train.ema_start <= cfg.train.ema_end <= 1:
        raise ConfigError("train.ema_start <= train.ema_end must both lie in [0, 1]")
    for name in ("odometry_gate_m", "odometry_gate_deg"):
        if not getattr(cfg.align, name) > 0:
            raise ConfigError(
                f"align.{name} must be > 0 (a large value lets every odometry edge through), "
                f"got {getattr(cfg.align, name)}"
            )
    for name in ("views", "odometry_views"):
        if getattr(cfg.align, name) < 1:
            raise ConfigError(
                f"align.{name} must be >= 1 (1: each pair once), got {getattr(cfg.align, name)}"
            )
    if cfg.align.max_disagreeing_views < 0:
        raise ConfigError(
            "align.max_disagreeing_views must be >= 0 (0: every view agrees), got "
            f"{cfg.align.max_disagreeing_views}"
        )
    if cfg.align.odometry_icp_m < 0:
        raise ConfigError(
            f"align.odometry_icp_m must be >= 0 (0: no ICP), got {cfg.align.odometry_icp_m}"
        )
    if not cfg.align.gnss_prior_scale > 0:
        raise ConfigError(
            f"align.gnss_prior_scale must be > 0 (1: the inflated fixes as they are), "
            f"got {cfg.align.gnss_prior_scale}"
        )
    seeds = cfg.sim.train_seeds
    if cfg.sim.seed in seeds or len(set(seeds)) != len(seeds):
        raise ConfigError(
            f"sim.train_seeds must name other worlds than sim.seed ({cfg.sim.seed}), each once, "
            f"got {seeds}"
        )
    stop = cfg.sim.fleet.stop_duration
    if len(stop) != 2 or not 0 <= stop[0] <= stop[1]:
        raise ConfigError(
            f"sim.fleet.stop_duration needs [min, max] seconds with 0 <= min <= max, got {stop}"
        )
