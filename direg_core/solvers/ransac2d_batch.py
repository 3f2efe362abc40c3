"""SE(2) RANSAC for a batch of pairs at once, in torch: every pair's hypotheses scored as tensor
operations on the device (CPU or CUDA), the same poses as ``ransac2d.ransac_2d``.

Each pair gets the numpy solver's own draws (``np.random.default_rng(cfg.seed)``: the preemption
subset, then ``i``, ``j`` per hypothesis batch), drawn on the host in one pass over the batch and
moved to the device once. Everything per hypothesis runs on the device for all pairs together:
the 2-point poses, the sample checks, the correction gate, the soft position prior, the inlier
counts (preemptive for K > ``PREEMPT_SUBSET``), the best pose, the early stop and the rival poses.
The arithmetic follows the numpy solver's operation by operation (float32 hypotheses, float64
poses and scores, squared residuals as the product of its ``score_terms`` and
``score_columns`` in float64), so on the same input both choose the same hypothesis; the refit on
its inliers (``refine_staged``: a few small least-squares fits) then runs in numpy, shared with
the numpy solver. Padding makes one (pairs, hypotheses, correspondences) problem of the batch; a
padded correspondence's column gives every hypothesis a squared residual of ``FAR``, so it is
never an inlier.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from direg_core.config import RansacConfig
from direg_core.solvers.ransac2d import (
    MAX_BATCH,
    MAX_BATCH_ELEMENTS,
    PREEMPT_KEEP,
    PREEMPT_SUBSET,
    SCORE_CHUNK_ELEMENTS,
    _required_iterations,
    checked_pair,
    score_columns,
    score_terms,
    solver_result,
)
from direg_core.solvers.result import SolverResult, check_threshold

# Elements of one (pairs, hypotheses, correspondences) residual temporary: the hypotheses are
# scored in chunks below this on CUDA (16 M float64, 128 MB), whatever the batch; on a CPU in
# the numpy solver's cache-sized chunks.
CHUNK_ELEMENTS = 1 << 24
# A padded correspondence's |q|^2 column entry: its squared residual under every hypothesis.
FAR = 1e30


@dataclass
class _Prepared:
    """One pair's host-side state: centred points, the numpy solver's draws, its prior."""

    P: np.ndarray  # (K, 2) float64 input frame
    Q: np.ndarray
    cp: np.ndarray
    cq: np.ndarray
    sub: np.ndarray | None  # preemption subset (sorted), None for K <= PREEMPT_SUBSET
    draws: list[tuple[np.ndarray, np.ndarray]]  # (i, j) per hypothesis batch
    anchor: np.ndarray | None


def _prepare(
    src: np.ndarray, tgt: np.ndarray, cfg: RansacConfig, anchor: object
) -> _Prepared | SolverResult:
    """The numpy solver's checks and draws for one pair, or its failed result."""
    checked = checked_pair(src, tgt)
    if isinstance(checked, SolverResult):
        return checked
    P, Q = checked
    K = len(P)
    sigma = float(cfg.prior_sigma_m)
    a_in = None if anchor is None or sigma <= 0 else np.asarray(anchor, float)[:2]
    rng = np.random.default_rng(cfg.seed)
    sub = np.sort(rng.choice(K, PREEMPT_SUBSET, replace=False)) if K > PREEMPT_SUBSET else None
    cap = max(1, min(MAX_BATCH, MAX_BATCH_ELEMENTS // (K if sub is None else len(sub))))
    draws, drawn = [], 0
    while drawn < cfg.iterations:
        B = min(cap, cfg.iterations - drawn)
        drawn += B
        i = rng.integers(K, size=B)
        j = rng.integers(K - 1, size=B)
        j += j >= i
        draws.append((i, j))
    return _Prepared(P, Q, P.mean(0), Q.mean(0), sub, draws, a_in)


def _pad_columns(cols: Sequence[np.ndarray], width: int) -> torch.Tensor:
    """(N, 9, width) float64 from each pair's (K, 9) transposed score columns, padded with
    columns whose squared residual is FAR under every hypothesis (their |q|^2 entry, whose
    coefficient is 1)."""
    out = np.zeros((len(cols), width, 9))
    out[..., 8] = FAR
    for n, c in enumerate(cols):
        out[n, : len(c)] = c
    return torch.from_numpy(out).transpose(1, 2).contiguous()


def _pad(rows: Sequence[np.ndarray], width: int, fill: float, dtype: torch.dtype) -> torch.Tensor:
    out = np.full((len(rows), width) + rows[0].shape[1:], fill, np.float64)
    for n, r in enumerate(rows):
        out[n, : len(r)] = r
    return torch.from_numpy(out).to(dtype)


def _score_rows(hyp: tuple[torch.Tensor, ...]) -> torch.Tensor:
    """(N, H, 9) float64 rows of hypotheses ``(cos, sin, tx, ty)`` (N, H): the numpy solver's
    ``score_terms``."""
    return torch.stack(score_terms(*(h.to(torch.float64) for h in hyp)), -1)


def _counts(hyp: tuple[torch.Tensor, ...], cols: torch.Tensor, tau2: float) -> torch.Tensor:
    """(N, H) int64 inliers of hypotheses ``(cos, sin, tx, ty)`` (N, H) on the (N, 9, K)
    ``score_columns`` of each pair: one batched product per chunk of hypotheses, chunks small
    enough on a CPU that the residuals stay in cache for the compare and the sum."""
    rows = _score_rows(hyp)
    N, H = rows.shape[:2]
    K = max(1, cols.shape[2])
    chunk = CHUNK_ELEMENTS if rows.device.type == "cuda" else SCORE_CHUNK_ELEMENTS
    step = max(1, chunk // (N * K))
    out = [(torch.bmm(rows[:, a : a + step], cols) < tau2).sum(-1) for a in range(0, H, step)]
    return torch.cat(out, 1) if out else torch.zeros((N, 0), dtype=torch.int64, device=cols.device)


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x`` (N, K, ...) rows ``idx`` (N, H) per pair."""
    return torch.gather(x, 1, idx[..., None].expand(-1, -1, x.shape[2]))


def ransac_2d_batch(
    problems: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray | None]],
    threshold: float,
    cfg: RansacConfig,
    device: str | torch.device = "cpu",
) -> list[SolverResult]:
    """``[ransac_2d(src, tgt, threshold, cfg, anchor) for src, tgt, anchor in problems]``, solved
    together on ``device``: the same poses, inliers, ambiguity and rivals (see the module).

    The one difference from calling the numpy solver per pair: ties in a preemptive cut are
    broken by hypothesis order in both (numpy's ``argpartition`` is not stable), so both keep the
    same hypotheses.
    """
    tau = check_threshold(threshold)
    results: list[SolverResult | None] = [None] * len(problems)
    prepared: list[tuple[int, _Prepared]] = []
    for n, (src, tgt, anchor) in enumerate(problems):
        p = _prepare(src, tgt, cfg, anchor)
        if isinstance(p, SolverResult):
            results[n] = p
        else:
            prepared.append((n, p))
    if prepared:
        pr = [p for _, p in prepared]
        for (n, p), best in zip(prepared, _solve(pr, tau, cfg, torch.device(device))):
            results[n] = _finish(p, best, tau, cfg)
    return [r for r in results if r is not None]


@dataclass
class _Best:
    """One pair's RANSAC outcome before the refit: centred-frame hypotheses (float64)."""

    pose: tuple[float, float, float, float] | None
    drawn: int
    ambiguity: float
    rivals: list[tuple[np.float32, ...]]


def _solve(pr: list[_Prepared], tau: float, cfg: RansacConfig, dev: torch.device) -> list[_Best]:
    N = len(pr)
    Ks = [len(p.P) for p in pr]
    Kmax = max(Ks)
    f64, f32 = torch.float64, torch.float32
    Pc = _pad([p.P - p.cp for p in pr], Kmax, 0.0, f64).to(dev)
    Qc = _pad([p.Q - p.cq for p in pr], Kmax, 0.0, f64).to(dev)
    # Each pair's score columns, padded with columns whose residual is FAR; the preemption
    # subset's columns (all of a pair's for K <= PREEMPT_SUBSET) likewise.
    subs = [p.sub if p.sub is not None else np.arange(len(p.P)) for p in pr]
    cols_np = [score_columns(p.P - p.cp, p.Q - p.cq) for p in pr]
    cols = _pad_columns([c.T for c in cols_np], Kmax).to(dev)
    cols_sub = _pad_columns([c[:, s].T for c, s in zip(cols_np, subs)], max(map(len, subs)))
    cols_sub = cols_sub.to(dev)
    preempt = torch.tensor([p.sub is not None for p in pr], device=dev)
    tau2 = tau * tau
    sigma = float(cfg.prior_sigma_m)
    gate_t, gate_r = float(cfg.max_correction_m), math.radians(cfg.max_correction_deg)
    has_prior = torch.tensor([p.anchor is not None for p in pr], device=dev)
    anc = np.array([p.anchor if p.anchor is not None else np.zeros(2) for p in pr])
    cps, cqs = np.array([p.cp for p in pr]), np.array([p.cq for p in pr])
    # The prior cost's float32 constants, as numpy rounds the Python floats it is given.
    ax = torch.tensor((anc[:, 0] - cps[:, 0]), dtype=f32, device=dev)[:, None]
    ay = torch.tensor((anc[:, 1] - cps[:, 1]), dtype=f32, device=dev)[:, None]
    bx = torch.tensor((cqs[:, 0] - anc[:, 0]), dtype=f32, device=dev)[:, None]
    by = torch.tensor((cqs[:, 1] - anc[:, 1]), dtype=f32, device=dev)[:, None]
    k_prior = float(np.float32(0.5 / (sigma * sigma))) if sigma > 0 else 0.0
    sub_share = torch.tensor([len(s) / len(p.P) for s, p in zip(subs, pr)], dtype=f32, device=dev)[
        :, None
    ]
    cp_t, cq_t = torch.from_numpy(cps).to(dev), torch.from_numpy(cqs).to(dev)

    n_batches = max(len(p.draws) for p in pr)
    best_score = torch.full((N,), -math.inf, dtype=f64, device=dev)
    best_count = torch.full((N,), -1, dtype=torch.int64, device=dev)
    best = torch.zeros((N, 4), dtype=f64, device=dev)
    running = torch.ones(N, dtype=torch.bool, device=dev)
    drawn = torch.zeros(N, dtype=torch.int64, device=dev)
    scored: list[tuple[torch.Tensor, torch.Tensor]] = []  # (hyp32 (N, H, 4), score or -inf)
    for b in range(n_batches):
        B = max(len(p.draws[b][0]) if b < len(p.draws) else 0 for p in pr)
        ii = np.zeros((N, B), np.int64)
        jj = np.ones((N, B), np.int64)
        present = np.zeros((N, B), bool)
        for n, p in enumerate(pr):
            if b < len(p.draws):
                i, j = p.draws[b]
                ii[n, : len(i)], jj[n, : len(j)], present[n, : len(i)] = i, j, True
        i_t, j_t = torch.from_numpy(ii).to(dev), torch.from_numpy(jj).to(dev)
        live = torch.from_numpy(present).to(dev) & running[:, None]
        drawn = drawn + torch.where(running, live.sum(1), 0)
        pi, pj, qi, qj = _gather(Pc, i_t), _gather(Pc, j_t), _gather(Qc, i_t), _gather(Qc, j_t)
        ds, dt = pj - pi, qj - qi
        ls = torch.hypot(ds[..., 0], ds[..., 1])
        lt = torch.hypot(dt[..., 0], dt[..., 1])
        ok = live & (ls >= cfg.min_sample_distance) & (ls > 0)
        ok &= (ls - lt).abs() <= 2.0 * tau
        ang = torch.atan2(ds[..., 0] * dt[..., 1] - ds[..., 1] * dt[..., 0], (ds * dt).sum(-1))
        c, s = torch.cos(ang), torch.sin(ang)
        mp, mq = 0.5 * (pi + pj), 0.5 * (qi + qj)
        tx = mq[..., 0] - (c * mp[..., 0] - s * mp[..., 1])
        ty = mq[..., 1] - (s * mp[..., 0] + c * mp[..., 1])
        if gate_r > 0:
            ok &= ang.abs() <= gate_r
        if gate_t > 0:
            ok &= (
                torch.hypot(
                    tx + cq_t[:, :1] - (c * cp_t[:, :1] - s * cp_t[:, 1:]),
                    ty + cq_t[:, 1:] - (s * cp_t[:, :1] + c * cp_t[:, 1:]),
                )
                <= gate_t
            )
        hyp = (c.to(f32), s.to(f32), tx.to(f32), ty.to(f32))
        cost = torch.zeros_like(hyp[0])
        if k_prior > 0:
            h0, h1, h2, h3 = hyp
            dx = h0 * ax - h1 * ay + h2 + bx
            dy = h1 * ax + h0 * ay + h3 + by
            cost = torch.where(has_prior[:, None], k_prior * (dx * dx + dy * dy), 0.0)
        neg = torch.tensor(-math.inf, dtype=f64, device=dev)
        # Preemptive pairs: subset counts, the best PREEMPT_KEEP of the valid ones in hypothesis
        # order on ties (a stable sort), then full counts for those; others: full counts.
        pre_counts = _counts(hyp, cols_sub, tau2)
        pre = pre_counts.to(f64)
        pre = torch.where(has_prior[:, None], pre - (cost * sub_share).to(f64), pre)
        pre = torch.where(ok, pre, neg)
        n_ok = ok.sum(1)
        n_keep = torch.minimum(n_ok, torch.clamp(torch.ceil(PREEMPT_KEEP * n_ok), min=1))
        order = torch.sort(-pre, dim=1, stable=True).indices
        rank = torch.empty_like(order)
        rank.scatter_(1, order, torch.arange(B, device=dev).expand(N, B))
        kept = torch.where(preempt[:, None], ok & (rank < n_keep[:, None]), ok)
        # A non-preemptive pair's subset is all of it: its subset counts are its counts. The
        # kept hypotheses of preemptive pairs (first in hypothesis order) are counted on all K.
        counts = torch.where(kept, pre_counts, 0)
        if bool(preempt.any()):
            Hk = int(torch.where(preempt, n_keep, 0).max())
            arange = torch.arange(B, device=dev).expand(N, B)
            first = torch.sort(torch.where(kept, arange, B + arange), 1).indices[:, :Hk]
            sel = tuple(h.gather(1, first) for h in hyp)
            full = _counts(sel, cols, tau2)
            take = preempt[:, None] & kept.gather(1, first)
            counts = counts.scatter(1, first, torch.where(take, full, counts.gather(1, first)))
        scores = torch.where(kept, counts.to(f64) - cost.to(f64), neg)
        kk = torch.argmax(scores, 1)  # first maximum: the numpy solver's tie-break
        top = scores.gather(1, kk[:, None])[:, 0]
        any_kept = kept.any(1)
        better = running & any_kept & (top > best_score)
        pose = torch.stack([x.gather(1, kk[:, None])[:, 0] for x in (c, s, tx, ty)], 1)
        best = torch.where(better[:, None], pose, best)
        best_count = torch.where(better, counts.gather(1, kk[:, None])[:, 0], best_count)
        best_score = torch.where(better, top, best_score)
        scored.append(
            (torch.stack(hyp, -1), torch.where((running & any_kept)[:, None], scores, neg))
        )
        # The numpy solver checks its stop only after a batch that scored something.
        need = torch.tensor(
            [
                _required_iterations(float(bc) / K, cfg.confidence)
                for bc, K in zip(best_count.tolist(), Ks)
            ],
            dtype=f64,
            device=dev,
        )
        running = running & ~(any_kept & (drawn.to(f64) >= need))
        if not bool(running.any()):
            break
    return _rivals_batch(scored, best, best_score, drawn, cfg)


def _rivals_batch(
    scored: list[tuple[torch.Tensor, torch.Tensor]],
    best: torch.Tensor,
    best_score: torch.Tensor,
    drawn: torch.Tensor,
    cfg: RansacConfig,
) -> list[_Best]:
    """``ransac2d._rivals`` for every pair: the scored hypotheses distinct from the best, best
    first, each distinct from the ones before."""
    hyp32 = torch.cat([h for h, _ in scored], 1)  # (N, H, 4) float32
    hyp = hyp32.to(torch.float64)
    scores = torch.cat([s for _, s in scored], 1)

    def distinct(pose: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        # In the precision numpy computes it: float64 against the best pose, float32 against a
        # rival (the numpy solver's rivals are float32 scalars).
        c, s, tx, ty = h.unbind(-1)
        pc, ps, ptx, pty = (pose[:, k : k + 1] for k in range(4))
        dang = torch.rad2deg(torch.atan2(s * pc - c * ps, c * pc + s * ps).abs())
        return (torch.hypot(tx - ptx, ty - pty) >= cfg.distinct_m) | (dang >= cfg.distinct_deg)

    valid = torch.isfinite(scores)
    candidate = valid & distinct(best, hyp)
    found = torch.isfinite(best_score)
    support = torch.zeros_like(best_score)
    rivals: list[tuple[torch.Tensor, torch.Tensor]] = []  # (pose (N, 4) float32, has one (N,))
    for r in range(max(1, cfg.num_rivals)):
        has = candidate.any(1) & found & (best_score > 0)
        k = torch.argmax(torch.where(candidate, scores, -math.inf), 1)
        pose = hyp32.gather(1, k[:, None, None].expand(-1, 1, 4))[:, 0]
        if r == 0:
            sk = scores.gather(1, k[:, None])[:, 0]
            support = torch.where(has, torch.clamp(sk / best_score, min=0.0), 0.0)
        rivals.append((pose, has))
        candidate = candidate & distinct(pose, hyp32) & has[:, None]
    best_h = best.cpu().numpy()
    found_h, drawn_h, support_h = found.cpu().numpy(), drawn.cpu().numpy(), support.cpu().numpy()
    riv = [(p.cpu().numpy(), h.cpu().numpy()) for p, h in rivals[: cfg.num_rivals]]
    out = []
    for n in range(len(best_h)):
        poses = []
        for p, h in riv:
            if not h[n]:
                break
            poses.append(tuple(np.float32(x) for x in p[n]))
        out.append(
            _Best(
                tuple(float(x) for x in best_h[n]) if found_h[n] else None,  # type: ignore[arg-type]
                int(drawn_h[n]),
                float(support_h[n]),
                poses,
            )
        )
    return out


def _finish(p: _Prepared, b: _Best, tau: float, cfg: RansacConfig) -> SolverResult:
    """The numpy solver's last stage (``ransac2d.solver_result``) for one pair."""
    return solver_result(p.P, p.Q, p.cp, p.cq, b.pose, b.drawn, b.ambiguity, b.rivals, tau, cfg)
