"""One pair in -> pose, correspondences and inlier ratio out.

The same object serves the trainer's teacher, ``direg register``, ``direg eval`` and
``register_node``, so online poses and training pseudo-poses are computed by the same code.
The network sees each scan in its own frame; the source's points are then moved by the prior
(``T_prior``, a guess of ``T_target_from_source``, e.g. from GNSS) into the target's frame, where
matching and RANSAC find the correction (``voxelize_pair``).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from direg_core.cloud import Scan, ScanPair, dimension_mismatch
from direg_core.config import DiregConfig, inlier_threshold, without_prior
from direg_core.errors import DiregInputError
from direg_core.matching import feature_correspondences, nearest_only
from direg_core.model.features import extract_features
from direg_core.registration import Registration, failed_registration
from direg_core.solvers import SolverResult, solve_many
from direg_core.solvers.icp import icp
from direg_core.transforms import rotation_error_deg, translation_error
from direg_core.views import agreed_views, kept_pose
from direg_core.voxelize import (
    Voxels,
    rotated_source_views,
    turned_view,
    voxelize_pair,
    voxelize_scan,
)

# Scans a ``Registrar.from_checkpoint`` keeps features of: a stream reuses the previous scan's.
STREAM_CACHE = 2


@dataclass
class _Cloud:
    voxels: Voxels
    features: torch.Tensor | None = None


@dataclass
class _Cached(_Cloud):
    scan: Scan = field(kw_only=True)
    # registrar.views' turned views of the scan in its own frame, by (j, views)
    turned: dict[tuple[int, int], _Cloud] = field(default_factory=dict)


@dataclass
class _Correction:
    """One direction's solve: the correction aligning the moving voxels to the fixed ones, the
    nearest-neighbour correspondences, RANSAC's result and the seconds matching / solving took."""

    T: np.ndarray
    correspondences: np.ndarray
    result: SolverResult
    t_match: float
    t_solve: float
    disagreeing: int = 0  # registrar.views: views that do not agree with this pose


class Registrar:
    """Teacher network + nearest-neighbour matching + RANSAC (+ ICP) on one or many pairs."""

    def __init__(
        self, cfg: DiregConfig, model: torch.nn.Module, device: str = "cpu", cached_scans: int = 0
    ) -> None:
        self.cfg = cfg
        self.device = device
        self.model = model
        self.inlier_threshold = inlier_threshold(cfg)
        # Without a prior there is nothing for the RANSAC prior gate to bound.
        self._ransac_no_prior = without_prior(cfg.ransac)
        # The voxels and features of the last ``cached_scans`` scans (by object): a stream
        # registers each scan as the source of one pair and the target of the next. Used only
        # while the model is in eval mode; 0 for a model whose weights change (the teacher).
        self.cached_scans = cached_scans
        self._cache: OrderedDict[int, _Cached] = OrderedDict()

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, device: str = "cpu", overrides: dict[str, Any] | None = None
    ) -> Registrar:
        """The deployed model of a checkpoint (its EMA teacher) with the config it was trained
        with: ``Registrar.from_checkpoint("runs/train/best.pt").register(source, target, T)``;
        ``overrides``: nested registration settings on top (``{"registrar": {"views": 3}}``)."""
        from direg_core.training.checkpoint import load_model_for_inference

        cfg, model = load_model_for_inference(path, device, overrides=overrides)
        return cls(cfg, model, device, cached_scans=STREAM_CACHE)

    def set_model(self, model: torch.nn.Module) -> None:
        """Swap the network (hot reload); the caller makes sure no registration is running."""
        self.model = model
        self._cache.clear()

    def register(
        self, source: Scan, target: Scan, T_prior: np.ndarray | None = None
    ) -> Registration:
        """Register ``source`` to ``target``; ``T_prior`` guesses ``T_target_from_source`` (None:
        no guess, identity and a global RANSAC search whatever ``ransac.max_correction_*`` say).
        A cloud that does not fit the config's dimension (a room under the 2-D radar setting) is a
        ``DiregInputError``."""
        for role, scan in (("source", source), ("target", target)):
            hit = self._cache.get(id(scan)) if self._caching() else None
            if hit is not None and hit.scan is scan:
                continue  # checked when it entered the cache (a stream's scan is in two pairs)
            why = dimension_mismatch(scan.points, self.cfg.voxel.dim, self.cfg.voxel.voxel_size)
            if why:
                name = f" '{scan.frame_id}'" if scan.frame_id else ""
                raise DiregInputError(f"{role} cloud{name}: {why}")
        pair = ScanPair(
            source,
            target,
            np.eye(4) if T_prior is None else T_prior,
            prior_known=T_prior is not None,
        )
        return self.register_many([pair])[0]

    def voxelize_pair(self, pair: ScanPair) -> tuple[Voxels, Voxels]:
        """Each scan voxelised in its own frame, the source's points moved by the prior
        (``direg_core.voxelize.voxelize_pair``); reused for cached scans."""
        own = self._cached_voxels if self._caching() else None
        return voxelize_pair(pair, self.cfg.voxel, self.cfg.registrar.source_frame, own)

    def _caching(self) -> bool:
        return self.cached_scans > 0 and not self.model.training

    def _cached_voxels(self, scan: Scan) -> Voxels:
        hit = self._cache.get(id(scan))
        if hit is not None and hit.scan is scan:
            self._cache.move_to_end(id(scan))
            return hit.voxels
        vox = voxelize_scan(scan, self.cfg.voxel)
        self._cache[id(scan)] = _Cached(vox, scan=scan)  # trimmed once the features are in
        return vox

    def _cached_turned(self, scan: Scan, j: int, views: int) -> Voxels:
        """A scan's turned view (``registrar.views``), kept with its voxels: a scan is the source
        of several pairs of a fleet's odometry, each of which turns it the same way."""
        self._cached_voxels(scan)
        entry = self._cache[id(scan)]
        if (j, views) not in entry.turned:
            entry.turned[j, views] = _Cloud(turned_view(scan, self.cfg.voxel, j, views))
        return entry.turned[j, views].voxels

    def _features(self, clouds: Sequence[Voxels]) -> list[torch.Tensor]:
        """Features of each cloud in one batched forward, but for cached scans' clouds that have
        them (a moved source shares its scan's ``coords`` array, so that array names it)."""
        if not self._caching():
            return extract_features(self.model, clouds, self.device) if clouds else []
        entries: dict[int, _Cloud] = {}
        for c in self._cache.values():
            entries[id(c.voxels.coords)] = c
            entries.update((id(t.voxels.coords), t) for t in c.turned.values())
        known = {k: e.features for k, e in entries.items() if e.features is not None}
        todo = {id(v.coords): v for v in clouds if id(v.coords) not in known}
        if todo:
            new = extract_features(self.model, list(todo.values()), self.device)
            for key, f in zip(todo, new):
                known[key] = f
                if key in entries:
                    entries[key].features = f
        while len(self._cache) > self.cached_scans:  # keep the most recently used
            self._cache.popitem(last=False)
        return [known[id(v.coords)] for v in clouds]

    def register_many(
        self,
        pairs: Sequence[ScanPair],
        voxels: Sequence[tuple[Voxels, Voxels]] | None = None,
        check_cycle: bool = False,
        ambiguity_cutoff: float = 0.0,
    ) -> list[Registration]:
        """Register several pairs with one batched network forward; failures are marked, not raised.
        A pair whose ``prior_known`` is False has a placeholder ``T_prior``: the prior gate and the
        position prior are off for it.
        ``check_cycle``: also register target -> source (same features, matched the other way)
        and store the disagreement in ``cycle_error_m`` / ``cycle_error_deg``, except for poses
        whose ``ambiguity`` is at or above ``ambiguity_cutoff`` (0: none), which an ambiguity gate
        refuses anyway (their cycle error stays NaN)."""
        t0 = time.perf_counter()
        if voxels is None:
            voxels = [self.voxelize_pair(p) for p in pairs]
        min_pts = self.cfg.registrar.min_points
        usable = [
            i for i, (sv, tv) in enumerate(voxels) if len(sv) >= min_pts and len(tv) >= min_pts
        ]
        # registrar.views: the usable sources turned (none for 1), each one forward and solve more.
        gate = self.cfg.registrar
        turned = [
            rotated_source_views(
                pairs[i],
                self.cfg.voxel,
                gate.source_frame,
                gate.views,
                self._cached_turned if self._caching() else None,
            )
            for i in usable
        ]
        clouds = [v for i in usable for v in voxels[i]] + [v for t in turned for v in t]
        feats = self._features(clouds)
        t_net = (time.perf_counter() - t0) / max(1, len(usable))
        failed = {
            i: failed_registration(
                pairs[i].T_prior,
                f"too few voxels (source {len(voxels[i][0])}, target {len(voxels[i][1])}; "
                f"need registrar.min_points={min_pts})",
                t_net,
            )
            for i in range(len(pairs))
            if i not in usable
        }
        dim = self.cfg.voxel.dim
        jobs = [
            (pairs[i], *voxels[i], feats[2 * k], feats[2 * k + 1]) for k, i in enumerate(usable)
        ]
        # The source's points are in the prior frame, so its sensor sits at the prior's
        # translation; the target's (the backward solve's moving cloud) at its own origin.
        # Each pair's source views: as it is, then turned (registrar.views), whose features
        # follow the pairs' own; the agreed view stands for the source from here on.
        turned_feats = iter(feats[2 * len(usable) :])
        sources = [
            [(sv, fs)] + [(v, next(turned_feats)) for v in turned[k]]
            for k, (_, sv, _, fs, _) in enumerate(jobs)
        ]
        solved = iter(
            self._corrections(
                [
                    (v, tv, f, ft, p.prior_known, p.T_prior[:dim, 3])
                    for (p, _, tv, _, ft), views in zip(jobs, sources)
                    for v, f in views
                ]
            )
        )
        fwd = self._choose_views(jobs, sources, solved)
        back: dict[int, _Correction] = {}
        if check_cycle:
            # Wrong poses (aliasing along periodic structure) rarely come out the same both ways;
            # poses an ambiguity gate refuses anyway need no reverse registration.
            redo = [
                k
                for k, f in enumerate(fwd)
                if not (ambiguity_cutoff > 0 and f.result.ambiguity >= ambiguity_cutoff)
            ]
            reverse = [
                (tv, sv, ft, fs, p.prior_known, np.zeros(dim))
                for p, sv, tv, fs, ft in (jobs[k] for k in redo)
            ]
            back = dict(zip(redo, self._corrections(reverse)))
        done = {
            i: self._finish(*jobs[k][:3], fwd[k], back.get(k), t_net) for k, i in enumerate(usable)
        }
        return [done[i] if i in done else failed[i] for i in range(len(pairs))]

    def _choose_views(
        self,
        jobs: list[tuple[ScanPair, Voxels, Voxels, torch.Tensor, torch.Tensor]],
        sources: list[list[tuple[Voxels, torch.Tensor]]],
        solved: Iterator[_Correction],
    ) -> list[_Correction]:
        """Each pair's forward correction: its one view's, or, of its views, the agreed one
        (``views.agreed_views``) with the mean pose of the views agreeing with it
        (``views.kept_pose``); that view's voxels then replace the pair's source in ``jobs``. The
        matching and solving times are the sums over the views."""
        fwd: list[_Correction] = []
        for k, views in enumerate(sources):
            tries = [next(solved) for _ in views]
            p, _, tv, _, ft = jobs[k]
            best, T, agreed = 0, tries[0].T, [0]
            if len(tries) > 1:
                counts = [
                    int(self._inliers(v, tv, t.correspondences, t.T).sum())
                    for (v, _), t in zip(views, tries)
                ]
                poses = [t.T for t in tries]
                agreed = agreed_views(
                    poses, [t.result.ok for t in tries], counts, self.cfg.registrar
                )
                best, T = agreed[0], kept_pose(poses, counts, agreed)
            jobs[k] = (p, views[best][0], tv, views[best][1], ft)
            fwd.append(
                replace(
                    tries[best],
                    T=T,
                    disagreeing=len(tries) - len(agreed) if tries[best].result.ok else 0,
                    t_match=sum(t.t_match for t in tries),
                    t_solve=sum(t.t_solve for t in tries),
                )
            )
        return fwd

    def _inliers(self, sv: Voxels, tv: Voxels, corr: np.ndarray, T: np.ndarray) -> np.ndarray:
        """Unsupervised inliers (the paper's): correspondences within tau_1 under ``T``."""
        dim = self.cfg.voxel.dim
        moved = sv.points[corr[:, 0]] @ T[:dim, :dim].T + T[:dim, 3]
        return np.linalg.norm(moved - tv.points[corr[:, 1]], axis=1) < self.inlier_threshold

    def _corrections(
        self,
        problems: Sequence[tuple[Voxels, Voxels, torch.Tensor, torch.Tensor, bool, np.ndarray]],
    ) -> list[_Correction]:
        """The correction aligning ``sv`` to ``tv`` for every ``(sv, tv, fs, ft, prior_known,
        anchor)``. RANSAC sees ``matching.top_k`` candidates per voxel
        and solves every problem of one prior kind together (``solve_many``); ``anchor``: ``sv``'s
        sensor position in its frame (``ransac.prior_sigma_m``)."""
        dim = self.cfg.voxel.dim
        matched = []
        for _, _, fs, ft, _, _ in problems:
            t0 = time.perf_counter()
            cand = feature_correspondences(
                fs, ft, self.cfg.matching.backend, self.cfg.matching.top_k
            )
            matched.append((cand, nearest_only(cand), time.perf_counter() - t0))
        results: dict[int, SolverResult] = {}
        t_solve = [0.0] * len(problems)
        for known in (True, False):
            ids = [k for k, pr in enumerate(problems) if pr[4] == known]
            if not ids:
                continue
            t0 = time.perf_counter()
            batch = [
                (sv.points[cand[:, 0]], tv.points[cand[:, 1]], anchor)
                for (sv, tv, _, _, _, anchor), (cand, _, _) in (
                    (problems[k], matched[k]) for k in ids
                )
            ]
            cfg = self.cfg.ransac if known else self._ransac_no_prior
            solved = solve_many(batch, dim, self.inlier_threshold, cfg, self.device)
            share = (time.perf_counter() - t0) / len(ids)
            for k, res in zip(ids, solved):
                results[k], t_solve[k] = res, share
        out = []
        for k, (sv, tv, *_) in enumerate(problems):
            T_corr = results[k].T
            if self.cfg.icp.enabled:
                t0 = time.perf_counter()
                T_corr = icp(sv.points, tv.points, T_corr, self.cfg.icp, dim)
                t_solve[k] += time.perf_counter() - t0
            _, corr, t_nn = matched[k]
            out.append(_Correction(T_corr, corr, results[k], t_nn, t_solve[k]))
        return out

    def _finish(
        self,
        pair: ScanPair,
        sv: Voxels,
        tv: Voxels,
        fwd: _Correction,
        back: _Correction | None,
        t_net: float,
    ) -> Registration:
        """One pair's registration from its forward (and reverse) corrections: inlier ratio,
        gates, cycle error."""
        t0 = time.perf_counter()
        T_corr, corr, res = fwd.T, fwd.correspondences, fwd.result
        t_nn, t_solve = fwd.t_match, fwd.t_solve
        cycle_m = cycle_deg = float("nan")
        if back is not None:
            t_nn += back.t_match
            t_solve += back.t_solve
            cycle_m = translation_error(T_corr @ back.T, np.eye(4))
            cycle_deg = rotation_error_deg(T_corr @ back.T, np.eye(4))
        inliers = self._inliers(sv, tv, corr, T_corr)
        ratio = float(inliers.mean()) if len(inliers) else 0.0
        gate = self.cfg.registrar
        refused = (
            [f"inlier ratio {ratio:.3f} < registrar.min_inlier_ratio {gate.min_inlier_ratio}"]
            if ratio < gate.min_inlier_ratio
            else []
        )
        if int(inliers.sum()) < gate.min_inliers:
            refused.append(
                f"inliers {int(inliers.sum())} < registrar.min_inliers {gate.min_inliers}"
            )
        if gate.max_ambiguity > 0 and res.ambiguity >= gate.max_ambiguity:
            refused.append(
                f"ambiguity {res.ambiguity:.2f} >= registrar.max_ambiguity "
                f"{gate.max_ambiguity} (a rival pose fits the matches nearly as well)"
            )
        ok, reason = not refused, "; ".join(refused)
        t_solve += time.perf_counter() - t0
        return Registration(
            T_target_from_source=T_corr @ pair.T_prior,
            T_correction=T_corr,
            inlier_ratio=ratio,
            num_correspondences=len(corr),
            correspondences=corr,
            inliers=inliers,
            source_voxels=sv,
            target_voxels=tv,
            runtime_s=t_net + t_nn + t_solve,
            ok=ok,
            reason=reason,
            timings={"network": t_net, "matching": t_nn, "solver": t_solve},
            cycle_error_m=cycle_m,
            cycle_error_deg=cycle_deg,
            ransac_iterations=res.iterations,
            ambiguity=res.ambiguity,
            T_rivals_target_from_source=tuple(T @ pair.T_prior for T in res.T_rivals),
            views_disagreeing=fwd.disagreeing,
        )
