"""Typed configuration: one small dataclass per stage, every default here and only here.

The defaults are the product's radar setting (what ``direg train`` runs with no file); presets under
``config/`` (``paper``: the paper's radar setting, ``3dmatch``, ``oxford``; ``presets.py`` finds
them) and ``--set`` override them. Unknown keys and wrongly typed values raise ``ConfigError``
naming the key path (``train.lr``), never a silent ignore (``config_io`` reads and writes them).
Why each departure from the paper has its value, with the figures: ``docs/DEPARTURES.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

from direg_core.mapping.config import AlignConfig
from direg_core.sim.config import SimConfig


@dataclass
class VoxelConfig:
    """Voxelisation and per-point input channels."""

    dim: Literal[2, 3] = 2
    voxel_size: float = 0.5
    # Per-point channels fed to the network, by name, in this order; none means constant ones
    # (3DMatch). Each is normalised as (x - offset) / scale.
    feature_fields: list[str] = field(default_factory=lambda: ["rcs"])
    feature_offset: list[float] = field(default_factory=lambda: [0.0])
    feature_scale: list[float] = field(default_factory=lambda: [10.0])


@dataclass
class ModelConfig:
    """FCGF ResUNetBN2C layout."""

    out_channels: int = 32
    # Narrower than FCGF's 32-64-128-256 / 64-64-64-128 (config/wide.yaml) at strides 4 and 8,
    # which hold most of its arithmetic: on radar it scored the same after 4,000 steps (85.0
    # against 84.0 % RR) and trains 1.6x faster (docs/RESULTS.md, 2026-12-20).
    encoder_channels: list[int] = field(default_factory=lambda: [32, 64, 64, 128])
    decoder_channels: list[int] = field(default_factory=lambda: [64, 64, 64, 64])
    conv1_kernel_size: int = 5
    bn_momentum: float = 0.05
    normalize_feature: bool = True


@dataclass
class MatchingConfig:
    """Feature nearest neighbours, source -> target (not mutual), as DiReg does."""

    backend: Literal["auto", "faiss", "torch"] = "auto"
    # Candidates per source voxel handed to RANSAC, nearest first (1: the paper's nearest
    # neighbour). On radar a voxel's nearest feature is its partner for ~6 % of voxels; 12 was
    # picked without GT (forward-backward agreement). IR and FMR always use the nearest one.
    top_k: int = 12


@dataclass
class RansacConfig:
    """Correspondence RANSAC: 2-point SE(2) in 2-D, open3d 3-point in 3-D."""

    iterations: int = 5000
    # tau_1 = inlier_threshold_voxels * voxel_size (the paper: 2 voxels)
    inlier_threshold_voxels: float = 2.0
    confidence: float = 0.999
    # 3-D: open3d CorrespondenceCheckerBasedOnEdgeLength similarity
    edge_length_ratio: float = 0.8
    # 2-D: reject samples whose two points are closer than this (m): two nearby points fix the
    # heading badly.
    min_sample_distance: float = 1.0
    refine: bool = True
    # Refit rounds (refit on the inliers -> recompute them) at each of these multiples of tau_1 in
    # turn (the paper: tau_1 only). A tighter last stage drops the matches that a 2-voxel band
    # admits on either side of the true partner (local optimisation, still correspondences only).
    refine_thresholds: list[float] = field(default_factory=lambda: [1.0, 0.5])
    # 2-D: hypotheses whose correction of the prior exceeds these are dropped before scoring
    # (0: off, a global search as in the paper). A gate at the prior's uncertainty keeps RANSAC
    # from preferring a slide along a guardrail over the true pose.
    max_correction_m: float = 0.0
    max_correction_deg: float = 0.0
    # 2-D: a soft position prior instead of (or beside) the hard gate: each hypothesis scores its
    # inlier count minus 0.5 (d / prior_sigma_m)^2, d how far it moves the source's sensor from
    # where the prior put it (the prior's heading is not trusted, so a rotation about the sensor
    # costs nothing). 0: off (the paper's count alone). A slide along a guardrail that fits a few
    # more matches than the truth loses to it when it needs a larger correction of the prior.
    # 4 m: the simulated consumer GNSS's relative error per axis, sqrt(2 (1.5^2 + 2.5^2)); set it
    # from the receiver's covariance on real drives.
    prior_sigma_m: float = 4.0
    # 2-D: a hypothesis at least this far (m, at the source centroid) or this much rotated from
    # the chosen pose is a rival pose; the best rival's support over the chosen one's is the
    # result's ``ambiguity``. Aliasing periods of radar scenes (guardrail posts, windows) are 3-4 m.
    distinct_m: float = 2.0
    distinct_deg: float = 3.0
    # 2-D: how many rival poses to report (best first, each distinct from the chosen pose and from
    # the rivals before it: a slide by one post, then by two); ``ambiguity`` uses the first, rival
    # negatives (``train.rival_negatives``) all. 0: none (ambiguity is still computed).
    num_rivals: int = 1
    seed: int = 0
    # 2-D: where hypotheses are scored. "numpy": per pair on the host; "torch": every pair of a
    # batch at once on the registrar's device (the same poses); "auto": torch on CUDA, numpy on a
    # CPU, where it is faster (bench.perf.solvers).
    backend: Literal["auto", "numpy", "torch"] = "auto"


@dataclass
class IcpConfig:
    """Point-to-point ICP after RANSAC (3DMatch: on at 0.07 m; radar: off)."""

    enabled: bool = False
    max_correspondence_distance: float = 0.07
    iterations: int = 30


@dataclass
class RegistrarConfig:
    """Gates on one registration, used by the nodes and by pseudo-label gating."""

    min_points: int = 10
    min_inlier_ratio: float = 0.0
    min_inliers: int = 3
    # Refuse a pose whose RANSAC found a rival pose with at least this fraction of its inliers
    # (``Registration.ambiguity``; 0: off; 2-D only): a slide along periodic structure.
    max_ambiguity: float = 0.0
    # "own": the network sees the source in its own frame, its points moved by the prior after, so
    # a scan's features are the same in every pair and a stream computes them once (RR level
    # with the paper's "prior", voxelised after the prior: docs/DEPARTURES.md). The teacher's:
    # train.teacher_source_frame.
    source_frame: Literal["own", "prior"] = "own"
    # Rotated views: the source is also registered turned about its sensor by 360/views degree
    # steps; the pose most views agree on (within view_agreement_m / _deg; a tie: the most
    # RANSAC inliers) wins, and the inlier-weighted mean of the views agreeing with it is kept.
    # The network is not exactly rotation invariant, so a slide along periodic posts seldom wins
    # in most views. Each view costs one source forward and one solve more: 3 views took RR on
    # 500 held-out pairs from 92.4 to 95.8 % at 1.6x the time per pair (docs/RESULTS.md,
    # 2026-12-25). 1: the source as it is. The teacher registers once.
    views: int = 1
    view_agreement_m: float = 0.5
    view_agreement_deg: float = 1.0


@dataclass
class PairMiningConfig:
    """How training / evaluation pairs are mined from drives by their coarse poses."""

    cross_drive_radius: float = 15.0
    max_heading_diff_deg: float = 60.0
    within_drive_gaps: list[int] = field(default_factory=lambda: [])
    max_pairs_per_scan: int = 2
    # Nearest scans a scan draws its pairs among (within the radius): bounds mining at
    # O(n log n) however many drives pass a place; 64 covers every candidate of the default fleet.
    candidates_per_scan: int = 64
    # Also pair scans of drives in opposite directions that face each other from this far ahead
    # (m; within the radius; 0: none), as direg align's facing edges do (align.facing_ahead_m).
    facing_ahead_m: float = 0.0
    tile_size: float = 250.0
    split_fractions: list[float] = field(default_factory=lambda: [0.7, 0.1, 0.2])
    seed: int = 0


@dataclass
class AugmentConfig:
    """Student augmentation: random rotation (about z in 2-D, a random axis in 3-D), centring."""

    max_rotation_deg: float = 360.0
    center: bool = True


TrainMode = Literal["direg", "shared", "teacher_aug", "supervised", "sgp"]


@dataclass
class TrainConfig:
    """The one trainer and its modes."""

    mode: TrainMode = "direg"
    epochs: int = 20
    max_steps: int = 0  # 0: epochs decide
    time_budget_s: float = 0.0  # 0: no budget; else stop (and schedule EMA) by wall time
    batch_size: int = 8
    # FCGF's 0.1 is for 3DMatch; radar batches (~1,500 voxels) picked 0.3 by the unsupervised
    # val FMR.
    lr: float = 0.3
    momentum: float = 0.8
    weight_decay: float = 1e-4
    lr_decay: float = 0.99  # ExponentialLR gamma, per epoch
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    val_every_steps: int = 0  # 0: once per epoch
    val_pairs: int = 64
    checkpoint_every_steps: int = 200
    seed: int = 0
    device: str = "cpu"
    # Threads per process (student, labeller); 0: split the available cores between them so they
    # never oversubscribe (direg_core/threads.py).
    num_threads: int = 0
    # Under torchrun (several ranks): BatchNorm statistics per rank, averaged over the ranks
    # after every step, or (True, CUDA only) synchronised in every forward by SyncBatchNorm.
    sync_batchnorm: bool = False
    # ---- Research options: the method's internals, each measured (docs/DEPARTURES.md); a
    # user seldom sets them. EMA, loss sampling, label gates, rivals, overlap, SGP. ----
    ema_start: float = 0.9
    ema_end: float = 1.0
    # tau_2 = positive_threshold_voxels * voxel_size
    positive_threshold_voxels: float = 2.0
    # Many-to-many cap: a voxel keeps at most this many positives, its nearest (0: all): a dense
    # voxel would otherwise dominate the positive sample.
    max_positives_per_voxel: int = 4
    # Sampled per *batch*, as FCGF's code does (num_pos_per_batch, num_hn_samples_per_batch): a
    # radar batch of 8 scans holds ~1,500 voxels, so per-pair counts would mine every voxel of the
    # batch as a hardest-negative candidate (measured: test IR 2.3 % vs 3.0 % after 800 steps).
    num_pos_per_batch: int = 1024
    num_neg_per_batch: int = 256
    pos_margin: float = 0.1
    neg_margin: float = 1.4
    # Negatives closer than this (voxels) to a positive's match are not mined: a neighbour of the
    # true partner is no negative at 0.5 m voxels.
    neg_exclusion_voxels: float = 2.0
    # Optional gate on pseudo-labels: skip a pair whose teacher inlier ratio is below this
    min_label_inlier_ratio: float = 0.0
    # Forward-backward gate: the teacher also registers target -> source and a pair whose two
    # poses disagree by more than this gets no positives (0: off, as the paper). Both limits apply
    # when set. An early teacher labels about half of all pairs wrong; this keeps the consistent.
    label_max_cycle_m: float = 1.0
    label_max_cycle_deg: float = 2.0
    # Optional ambiguity gate: a pair whose teacher RANSAC found a rival pose (``ransac.distinct_*``
    # away) with at least this fraction of the chosen pose's inliers gets no positives (0: off,
    # as the paper; 2-D only). Slides along periodic structure pass the forward-backward gate
    # (they are consistent both ways) but not this one.
    label_max_ambiguity: float = 0.0
    # Rival negatives: the point pairs the teacher RANSAC's rival poses (``ransac.num_rivals``)
    # would make positives (a slide along periodic posts pairs each post with its neighbour)
    # become negatives of the loss, hinged at neg_margin like the mined ones (off: the paper; 2-D).
    # In supervised mode the model's own RANSAC poses that ground truth calls wrong are the
    # rivals (the strong supervised reference; off: positives only, as FCGF trains).
    rival_negatives: bool = True
    # The rival term's weight in the loss (the FCGF terms weigh 1 each; 2 beat 1 and 3).
    rival_weight: float = 2.0
    # With a gate, batches shrink to the pairs that pass. label_pool > 1: the teacher labels
    # label_pool x batch_size candidates per step and the first batch_size usable ones train the
    # student (an epoch is every pair offered to the teacher once; supervised ignores it). 1: one
    # batch, as the paper; 3 fills a batch behind the forward-backward gate.
    label_pool: int = 3
    # The teacher's matching and refit (its labels and the unsupervised validation): the paper's
    # nearest neighbour and tau_1 refit by default, whatever matching.top_k and
    # ransac.refine_thresholds say for inference (a top-k teacher trained worse).
    teacher_top_k: int = 1
    teacher_refine_thresholds: list[float] = field(default_factory=lambda: [1.0])
    # The teacher's registrar.source_frame: the paper's "prior" whatever inference uses (two
    # runs with an "own"-frame teacher scored 88.8 / 88.6 % on the 500 held-out pairs against
    # 90.7 ± 0.8 %, docs/RESULTS.md 2026-12-24 (sixth)).
    teacher_source_frame: Literal["own", "prior"] = "prior"
    # The teacher's registrar.views (1: each source once, as the paper). With more, labels that
    # more than label_max_disagreeing_views views disagree with are second choices: they train
    # only where the step's pool has too few others (a hard gate would starve an early teacher).
    # 3 views: wrong labels 8.1 -> 1.1 % of the first choices, but the run scored 90.6 / 93.4 %
    # held out (1 / 3 inference views), one-view teachers 91.2-92.4 / 92.8-95.8 (docs/RESULTS.md,
    # 2026-12-25, third).
    teacher_views: int = 1
    label_max_disagreeing_views: int = 1
    # Label step t + 1 on a second thread (core) while the student trains on step t: its teacher
    # is one EMA update older than the sequential trainer's (direg, teacher_aug; see
    # training/overlap.py). False: the paper's order. On 2 cores it trains 2.2x the steps.
    overlap_teacher: bool = True
    # Where the overlapped teacher runs: "process" (its own core, no shared GIL) or "thread"
    # (no start-up, nothing pickled). CUDA tensors stay in the training process: on a GPU
    # device "process" runs as "thread".
    overlap_worker: str = "process"
    # SGP relabels every training pair every this many epochs (its teacher-student rounds).
    sgp_every_epochs: int = 2
    # SGP's verifier (its overlap_thr): a label trains only where this share of the pair's
    # source voxels lies within 1.4 voxels of a target voxel under it (open3d's fitness). On the
    # default world FPFH's first round keeps 70 % of the pairs, 43 % of those right.
    sgp_min_fitness: float = 0.3


@dataclass
class EvalConfig:
    """Success thresholds: one definition each, used by eval, bench and the demo."""

    rte_threshold: float = 0.5
    rre_threshold_deg: float = 1.0
    fmr_inlier_distance: float = 1.0
    fmr_inlier_ratio: float = 0.05


@dataclass
class DataConfig:
    """Where training data comes from."""

    # store: a folder made by `direg index` (scans read from disk as training asks for them)
    source: Literal["sim", "bags", "store", "oxford", "threedmatch"] = "sim"
    paths: list[str] = field(default_factory=list)
    points_topic: str = "/radar/points"
    coarse_topic: str = "/gnss/odom"
    gt_topic: str = "/ground_truth/odom"
    tf_static_topic: str = "/tf_static"  # sensor mount base -> sensor; identity where absent
    # Odometry samples further apart than this are not interpolated across (a GNSS outage must
    # not become a straight-line pose); such scans get no pose.
    max_pose_gap_s: float = 1.0
    mining: PairMiningConfig = field(default_factory=PairMiningConfig)


@dataclass
class DiregConfig:
    """Everything one run needs; stored inside every checkpoint."""

    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)
    icp: IcpConfig = field(default_factory=IcpConfig)
    registrar: RegistrarConfig = field(default_factory=RegistrarConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    data: DataConfig = field(default_factory=DataConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    align: AlignConfig = field(default_factory=AlignConfig)


def inlier_threshold(cfg: DiregConfig) -> float:
    """tau_1 in metres: ``ransac.inlier_threshold_voxels * voxel.voxel_size`` (radar: 1 m)."""
    return cfg.ransac.inlier_threshold_voxels * cfg.voxel.voxel_size


def without_prior(r: RansacConfig) -> RansacConfig:
    """``r`` with the prior gate and the position prior off: for pairs whose prior is a
    placeholder (no guess known), where RANSAC must search globally on inliers alone."""
    return replace(r, max_correction_m=0.0, max_correction_deg=0.0, prior_sigma_m=0.0)


def teacher_config(cfg: DiregConfig) -> DiregConfig:
    """The config the teacher registers with: ``cfg`` with ``matching.top_k``,
    ``ransac.refine_thresholds`` and ``registrar.source_frame`` taken from
    ``train.teacher_top_k`` / ``teacher_refine_thresholds`` / ``teacher_source_frame`` /
    ``teacher_views`` (``registrar.views`` is for inference)."""
    return replace(
        cfg,
        matching=replace(cfg.matching, top_k=cfg.train.teacher_top_k),
        ransac=replace(cfg.ransac, refine_thresholds=list(cfg.train.teacher_refine_thresholds)),
        registrar=replace(
            cfg.registrar,
            source_frame=cfg.train.teacher_source_frame,
            views=cfg.train.teacher_views,
        ),
    )


def in_channels(cfg: VoxelConfig) -> int:
    """Input channels of the network for this voxel config (constant ones when no fields)."""
    return max(1, len(cfg.feature_fields))
