"""SE(2) RANSAC from 2-point samples, vectorised over batches of hypotheses in numpy.

Why not open3d in 2-D: its 3-point samples waste draws on a planar problem with 3 DoF, and a
2-point sample fixes an SE(2) pose exactly, so the same number of draws hits an all-inlier sample
far more often (probability w^2 instead of w^3).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, cast

import numpy as np

from direg_core.config import RansacConfig
from direg_core.solvers.refine import refine_staged
from direg_core.solvers.result import (
    SolverResult,
    check_pair,
    check_threshold,
    failed_result,
    is_degenerate,
)
from direg_core.transforms import se2

# Hypotheses scored at once; the residual arrays are (batch, K), so the batch shrinks with K to keep
# each temporary near 4 M float32 (16 MB): 5000 hypotheses for K <= 800, 800 for K = 5000.
MAX_BATCH = 5000
MAX_BATCH_ELEMENTS = 1 << 22
# Preemptive scoring for large K (top-k candidates: K = k x voxels): every hypothesis of a batch is
# scored on a fixed random subset of this many correspondences and only the best PREEMPT_KEEP of
# them on all K. K up to the subset size (nearest-neighbour matching of a radar scan) scores all.
PREEMPT_SUBSET = 512
PREEMPT_KEEP = 0.05


def score_columns(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """(9, K) float64 columns of centred correspondences ``P``, ``Q`` (K, 2) that turn the squared
    residual of every hypothesis into one matrix product with ``score_rows``:
    ``||R p + t - q||^2 = score_rows(h) @ score_columns(P, Q)``."""
    px, py, qx, qy = P[:, 0], P[:, 1], Q[:, 0], Q[:, 1]
    return np.stack(
        [
            np.ones_like(px),
            px,
            py,
            qx,
            qy,
            px * qx + py * qy,
            px * qy - py * qx,
            px * px + py * py,
            qx * qx + qy * qy,
        ]
    )


def score_terms(c: Any, s: Any, tx: Any, ty: Any) -> list[Any]:
    """The nine factors per hypothesis ``(cos, sin, tx, ty)`` that pair with ``score_columns``, by
    arithmetic alone, so numpy arrays and torch tensors (the batched solver) get the same terms.
    Expanded, ``|R p + t - q|^2 = (c^2 + s^2)|p|^2 + |q|^2 + |t|^2 + 2 t.(R p) - 2 q.(R p) -
    2 t.q``; the ``c^2 + s^2`` term keeps it exact for a float32 (c, s) that is not quite a unit
    vector."""
    return [
        tx * tx + ty * ty,
        2 * (c * tx + s * ty),
        2 * (c * ty - s * tx),
        -2 * tx,
        -2 * ty,
        -2 * c,
        -2 * s,
        c * c + s * s,
        c * 0 + 1,
    ]


def score_rows(c: np.ndarray, s: np.ndarray, tx: np.ndarray, ty: np.ndarray) -> np.ndarray:
    """(B, 9) float64 rows of hypotheses ``(cos, sin, tx, ty)``: ``score_terms``, one row each."""
    return np.stack(score_terms(*(np.asarray(x, np.float64) for x in (c, s, tx, ty))), 1)


# Hypotheses per matrix product: (rows x K) float64 residuals of at most 128 k elements (1 MB),
# which stay in cache for the compare and the count that follow.
SCORE_CHUNK_ELEMENTS = 1 << 17


def _inlier_counts(hyp: tuple[np.ndarray, ...], cols: np.ndarray, tau2: float) -> np.ndarray:
    """Correspondences within tau of each hypothesis ``(cos, sin, tx, ty)`` ((B,) int64), from
    ``score_columns``. One product per chunk instead of ~16 passes over (B, K) temporaries: a
    tenth of the time at 5,000 hypotheses."""
    rows = score_rows(*hyp)
    out = np.empty(len(rows), np.int64)
    step = max(1, SCORE_CHUNK_ELEMENTS // max(1, cols.shape[1]))
    for a in range(0, len(rows), step):
        out[a : a + step] = np.count_nonzero(rows[a : a + step] @ cols < tau2, axis=1)
    return out


def _required_iterations(inlier_fraction: float, confidence: float, sample_size: int = 2) -> float:
    """Standard RANSAC bound: draws needed to hit one all-inlier sample with ``confidence``."""
    if not 0.0 < confidence < 1.0:
        return math.inf
    p = inlier_fraction**sample_size
    if p <= 0.0:
        return math.inf
    if p >= 1.0:
        return 0.0
    return math.log(1.0 - confidence) / math.log(1.0 - p)


def _prior_cost(
    hyp: tuple[np.ndarray, ...], anchor: np.ndarray, cp: np.ndarray, cq: np.ndarray, sigma: float
) -> np.ndarray:
    """0.5 (d / sigma)^2 per centred hypothesis (``cp``, ``cq``: the centroids), d how far it
    moves the input-frame point ``anchor``: a -> R (a - cp) + t + cq."""
    c, s, tx, ty = hyp
    ax, ay = float(anchor[0] - cp[0]), float(anchor[1] - cp[1])
    dx = c * ax - s * ay + tx + float(cq[0] - anchor[0])
    dy = s * ax + c * ay + ty + float(cq[1] - anchor[1])
    return (0.5 / (sigma * sigma)) * (dx * dx + dy * dy)


def checked_pair(src: np.ndarray, tgt: np.ndarray) -> tuple[np.ndarray, np.ndarray] | SolverResult:
    """(P, Q) as float64 (K, 2) arrays, or the failed result of a pair RANSAC cannot solve (fewer
    than 2 correspondences, coincident points); malformed arrays raise ``DiregInputError``."""
    P, Q = check_pair(src, tgt, 2, "src", "tgt")
    K = len(P)
    if K < 2:
        return failed_result(K, f"ransac_2d needs at least 2 correspondences, got {K}")
    bad = is_degenerate(P, Q)
    return failed_result(K, bad) if bad else (P, Q)


def ransac_2d(
    src: np.ndarray,
    tgt: np.ndarray,
    threshold: float,
    cfg: RansacConfig,
    anchor: np.ndarray | None = None,
) -> SolverResult:
    """Robust SE(2) pose from putative correspondences ``src[k] <-> tgt[k]``.

    ``src``, ``tgt``: (K, 2) (or (K, 3) with z ignored) row-aligned points; ``threshold``: inlier
    distance tau_1 in metres (the caller passes ``cfg.inlier_threshold_voxels * voxel_size``).
    Up to ``cfg.iterations`` 2-point samples are drawn with ``np.random.default_rng(cfg.seed)``
    (same seed and input -> same result). Samples are rejected before scoring when their two source
    points are closer than ``cfg.min_sample_distance`` (a short baseline makes the angle
    ill-conditioned) or when the source and target segment lengths differ by more than
    ``2 * threshold`` (two true inliers cannot, by the triangle inequality).
    Hypotheses are scored by inlier count (for K > ``PREEMPT_SUBSET``, preemptively: on a random
    subset first, the best ``PREEMPT_KEEP`` of each batch on all K), minus the soft position prior
    ``0.5 (d / cfg.prior_sigma_m)^2`` where ``cfg.prior_sigma_m > 0`` and ``anchor`` (the moving
    cloud's sensor position in the input frame, where the prior put it) is given, d how far the
    hypothesis moves the anchor (the subset score pays the same share of it); the best is refit by
    least squares on its inliers a few times (refit -> recompute inliers) when ``cfg.refine``, at
    each ``cfg.refine_thresholds`` multiple of ``threshold`` in turn (``refine_staged``); the
    result's ``ambiguity`` compares it with the best rival pose among the scored hypotheses (see
    ``SolverResult``). Stops early once the draws reach the
    ``cfg.confidence`` bound for the best inlier fraction so far. Too few correspondences,
    coincident points or no valid sample give ``ok=False`` with the identity, never an exception;
    malformed arrays or a non-positive threshold raise ``DiregInputError``.
    """
    tau = check_threshold(threshold)
    checked = checked_pair(src, tgt)
    if isinstance(checked, SolverResult):
        return checked
    P, Q = checked
    K = len(P)

    # Centre both sets: the expanded squared residual (score_columns) then cancels little, even
    # for map-frame coordinates.
    cp, cq = P.mean(0), Q.mean(0)
    Pc, Qc = P - cp, Q - cq
    cols = score_columns(Pc, Qc)
    tau2 = tau * tau
    min_d = float(cfg.min_sample_distance)
    max_len_diff = 2.0 * tau
    gate_t, gate_r = float(cfg.max_correction_m), math.radians(cfg.max_correction_deg)
    sigma = float(cfg.prior_sigma_m)
    a_in = None if anchor is None or sigma <= 0 else np.asarray(anchor, float)[:2]

    rng = np.random.default_rng(cfg.seed)
    sub = np.sort(rng.choice(K, PREEMPT_SUBSET, replace=False)) if K > PREEMPT_SUBSET else None
    batch_cap = max(1, min(MAX_BATCH, MAX_BATCH_ELEMENTS // (K if sub is None else len(sub))))
    # best = (c, s, tx, ty) in centred coordinates; its score (count, less the prior's cost) and
    # its inlier count, which the confidence bound needs
    best_score, best_count, best = -math.inf, -1, None
    # Every fully scored hypothesis, for the rival poses behind ``ambiguity`` (a few thousand rows).
    scored: list[tuple[tuple[np.ndarray, ...], np.ndarray]] = []
    drawn = 0
    while drawn < cfg.iterations:
        B = min(batch_cap, cfg.iterations - drawn)
        drawn += B
        i = rng.integers(K, size=B)
        j = rng.integers(K - 1, size=B)
        j += j >= i  # distinct pair without rejection sampling
        # ``take`` with integer rows, never fancy or boolean indexing of (B, 2) arrays: a tenth
        # of the time for these row gathers.
        ds = Pc.take(j, 0) - Pc.take(i, 0)
        dt = Qc.take(j, 0) - Qc.take(i, 0)
        ls, lt = np.hypot(ds[:, 0], ds[:, 1]), np.hypot(dt[:, 0], dt[:, 1])
        ok = np.flatnonzero((ls >= min_d) & (ls > 0) & (np.abs(ls - lt) <= max_len_diff))
        if not len(ok):
            continue
        i, j, ds, dt = i.take(ok), j.take(ok), ds.take(ok, 0), dt.take(ok, 0)
        pi, pj, qi, qj = Pc.take(i, 0), Pc.take(j, 0), Qc.take(i, 0), Qc.take(j, 0)
        # Least-squares SE(2) of two points: rotate ds onto dt, then match the midpoints.
        ang = np.arctan2(ds[:, 0] * dt[:, 1] - ds[:, 1] * dt[:, 0], (ds * dt).sum(1))
        c, s = np.cos(ang), np.sin(ang)
        mp = 0.5 * (pi + pj)
        mq = 0.5 * (qi + qj)
        tx = mq[:, 0] - (c * mp[:, 0] - s * mp[:, 1])
        ty = mq[:, 1] - (s * mp[:, 0] + c * mp[:, 1])
        if gate_t > 0 or gate_r > 0:
            # the hypothesis's translation in the input frame: t_c + cq - R cp
            keep = np.ones(len(ang), bool)
            if gate_r > 0:
                keep &= np.abs(ang) <= gate_r
            if gate_t > 0:
                keep &= (
                    np.hypot(
                        tx + cq[0] - (c * cp[0] - s * cp[1]), ty + cq[1] - (s * cp[0] + c * cp[1])
                    )
                    <= gate_t
                )
            if not keep.any():
                continue
            ang, c, s, tx, ty = ang[keep], c[keep], s[keep], tx[keep], ty[keep]
        hyp = (
            c.astype(np.float32),
            s.astype(np.float32),
            tx.astype(np.float32),
            ty.astype(np.float32),
        )
        cost = 0.0 if a_in is None else _prior_cost(hyp, a_in, cp, cq, sigma)
        if sub is None:
            counts = _inlier_counts(hyp, cols, tau2)
            scores = counts - cost
            k = int(np.argmax(scores))  # first maximum: deterministic tie-break
            kk = k
        else:
            pre = _inlier_counts(hyp, cols[:, sub], tau2)
            pre = pre - cost * (len(sub) / K) if a_in is not None else pre
            n_keep = min(len(pre), max(1, math.ceil(PREEMPT_KEEP * len(pre))))
            # Stable: ties at the cut keep the earlier hypotheses (the batched solver's rule).
            top = np.sort(np.argsort(-pre, kind="stable")[:n_keep])
            hyp = tuple(h[top] for h in hyp)
            counts = _inlier_counts(hyp, cols, tau2)
            scores = counts - (cost if a_in is None else cast(np.ndarray, cost)[top])
            kk = int(np.argmax(scores))
            k = int(top[kk])
        scored.append((hyp, scores))
        if scores[kk] > best_score:
            best_score, best_count = float(scores[kk]), int(counts[kk])
            best = (c[k], s[k], tx[k], ty[k])
        if drawn >= _required_iterations(best_count / K, cfg.confidence):
            break

    if best is None:
        return solver_result(P, Q, cp, cq, None, drawn, 0.0, [], tau, cfg)
    ambiguity, rivals = _rivals(scored, best, best_score, cfg)
    return solver_result(P, Q, cp, cq, best, drawn, ambiguity, rivals, tau, cfg)


def solver_result(
    P: np.ndarray,
    Q: np.ndarray,
    cp: np.ndarray,
    cq: np.ndarray,
    best: tuple | None,
    drawn: int,
    ambiguity: float,
    rivals: Sequence[tuple],
    tau: float,
    cfg: RansacConfig,
) -> SolverResult:
    """Both 2-D solvers' last stage: the failure of a search that scored nothing (``best`` None),
    else the refit of the best centred hypothesis on its inliers and the result."""
    K = len(P)
    if best is None:
        return failed_result(
            K,
            f"ransac_2d: no valid 2-point sample in {drawn} draws (all "
            f"pairs closer than ransac.min_sample_distance={cfg.min_sample_distance} m or with "
            f"segment lengths differing by > 2*threshold, or correcting the prior by more "
            f"than ransac.max_correction_m / max_correction_deg)",
            drawn,
        )
    T, inl = refine_staged(P, Q, _input_frame(best, cp, cq), tau, cfg)
    n = int(inl.sum())
    return SolverResult(
        T=T,
        inliers=inl,
        inlier_ratio=n / K,
        num_inliers=n,
        iterations=drawn,
        ok=n >= 2,
        reason="" if n >= 2 else "fewer than 2 inliers",
        ambiguity=ambiguity,
        T_rivals=tuple(_input_frame(r, cp, cq) for r in rivals),
    )


def _input_frame(hyp: tuple, cp: np.ndarray, cq: np.ndarray) -> np.ndarray:
    """A centred-frame hypothesis ``(cos, sin, tx, ty)`` as a 4x4 pose of the input points."""
    c, s, tx, ty = hyp
    T = se2(float(tx), float(ty), float(np.arctan2(s, c)))
    T[:2, 3] = T[:2, 3] + cq - T[:2, :2] @ cp  # q = R (p - cp) + t_c + cq
    return T


def _rivals(
    scored: list[tuple[tuple[np.ndarray, ...], np.ndarray]],
    best: tuple,
    best_score: float,
    cfg: RansacConfig,
) -> tuple[float, list[tuple]]:
    """(score (inliers, less any prior cost) of the best hypothesis that is another pose over
    the chosen one's, up to
    ``cfg.num_rivals`` rival hypotheses, best first); (0, []) without a rival.

    Poses are compared in the centred frame, i.e. at the source centroid, where a rotation
    moves no point: ``distinct_m`` apart there, or ``distinct_deg`` apart in heading. Each further
    rival is distinct from the chosen pose and from every rival before it (a slide by two posts,
    not the first slide again).
    """
    if best_score <= 0:
        return 0.0, []
    c = np.concatenate([h[0] for h, _ in scored])
    s = np.concatenate([h[1] for h, _ in scored])
    tx = np.concatenate([h[2] for h, _ in scored])
    ty = np.concatenate([h[3] for h, _ in scored])
    scores = np.concatenate([n for _, n in scored])

    def distinct(pose: tuple) -> np.ndarray:
        pc, ps, ptx, pty = pose
        # Heading difference via the relative rotation's (cos, sin): no angle wrapping to handle.
        dang = np.degrees(np.abs(np.arctan2(s * pc - c * ps, c * pc + s * ps)))
        return (np.hypot(tx - ptx, ty - pty) >= cfg.distinct_m) | (dang >= cfg.distinct_deg)

    candidate = distinct(best)
    rivals: list[tuple] = []
    support = 0.0
    # At least one pass: the ambiguity needs the best rival even where none is to be reported.
    while candidate.any() and len(rivals) < max(1, cfg.num_rivals):
        k = np.flatnonzero(candidate)[int(np.argmax(scores[candidate]))]
        if not rivals:  # a rival the prior costs more than its inliers has no support
            support = max(0.0, float(scores[k]) / best_score)
        rivals.append((c[k], s[k], tx[k], ty[k]))
        candidate &= distinct(rivals[-1])
    return support, rivals[: cfg.num_rivals]
