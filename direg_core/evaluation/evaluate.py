"""Run a registration method over pairs with ground truth and score it (eval, bench, demo)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np
from tqdm import tqdm

from direg_core.cloud import ScanPair, dimension_mismatch
from direg_core.config import DiregConfig, IcpConfig, inlier_threshold
from direg_core.config_io import with_overrides
from direg_core.errors import DiregInputError
from direg_core.evaluation.baselines import fpfh_register
from direg_core.evaluation.metrics import PairRecord, summarize
from direg_core.presets import node_parameters
from direg_core.registrar import Registrar
from direg_core.solvers.icp import icp
from direg_core.transforms import invert

# A method maps a pair to (T_target_from_source, source corr points, target corr points) where the
# correspondence points are in the prior frame (source moved by T_prior), for the GT inlier ratio.
Method = Callable[[ScanPair], tuple[np.ndarray, np.ndarray, np.ndarray]]


def gt_inlier_ratio(
    pair: ScanPair, src_c: np.ndarray, tgt_c: np.ndarray, threshold: float
) -> float:
    """Fraction of correspondences (prior frame) within ``threshold`` under the GT pose.

    NaN for a method without correspondences (the prior alone), so IR / FMR leave it out.
    """
    if len(src_c) == 0 or pair.T_gt is None:
        return float("nan")
    T = pair.T_gt @ invert(pair.T_prior)
    D = src_c.shape[1]
    moved = src_c @ T[:D, :D].T + T[:D, 3]
    return float(np.mean(np.linalg.norm(moved - tgt_c, axis=1) < threshold))


def learned_method(registrar: Registrar) -> Method:
    """The network + RANSAC (+ ICP) as an evaluation method."""

    def run(pair: ScanPair) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        reg = registrar.register_many([pair])[0]
        if reg.source_voxels is None:
            return reg.T_target_from_source, np.zeros((0, 3)), np.zeros((0, 3))
        assert reg.target_voxels is not None  # set together with source_voxels
        c = reg.correspondences
        return (
            reg.T_target_from_source,
            reg.source_voxels.points[c[:, 0]],
            reg.target_voxels.points[c[:, 1]],
        )

    return run


def fpfh_method(cfg: DiregConfig) -> Method:
    """Classical FPFH + the same RANSAC (+ ICP) on the same voxels."""

    def run(pair: ScanPair) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        res, src_c, tgt_c = fpfh_register(
            pair.source.points,
            pair.target.points,
            cfg.voxel.dim,
            cfg.voxel.voxel_size,
            cfg.ransac,
            cfg.icp,
            T_prior=pair.T_prior if pair.prior_known else None,
            return_correspondences=True,
            top_k=cfg.matching.top_k,
        )
        return res.T, src_c, tgt_c

    return run


def prior_method() -> Method:
    """The coarse prior (e.g. GNSS) alone."""

    def run(pair: ScanPair) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return pair.T_prior.copy(), np.zeros((0, 3)), np.zeros((0, 3))

    return run


def icp_refined(cfg: DiregConfig) -> DiregConfig:
    """``cfg`` with point-to-point ICP after RANSAC at tau_1 (radar: 1 m). The paper's radar setting
    has no ICP; scored both ways, the tables show how many of RANSAC's misses are near misses."""
    return replace(
        cfg, icp=replace(cfg.icp, enabled=True, max_correspondence_distance=inlier_threshold(cfg))
    )


ODOMETRY_PARAMETERS = "register_node_odometry.yaml"
CONFIG_SECTIONS = ("voxel", "matching", "ransac", "icp", "registrar")


def odometry_config(cfg: DiregConfig) -> DiregConfig:
    """``cfg`` with the registration settings of register_node's odometry recipe
    (``config/register_node_odometry.yaml``: consecutive scans with a GNSS guess; why each value,
    there), so that the demo's tracks and the node's replays run the same recipe."""
    params = node_parameters(ODOMETRY_PARAMETERS)
    return with_overrides(
        cfg, {k: v for k, v in params.items() if k.split(".")[0] in CONFIG_SECTIONS}
    )


def icp_stages(cfg: DiregConfig) -> list[float]:
    """Coarse-to-fine ICP distances from the prior: 4, 2, 1 x tau_1 (radar: 4-2-1 m)."""
    tau = inlier_threshold(cfg)
    return [4 * tau, 2 * tau, tau]


def prior_icp_baseline(cfg: DiregConfig) -> tuple[str, Method]:
    """The GNSS / prior + coarse-to-fine ICP baseline row: its table name and its method."""
    stages = icp_stages(cfg)
    return (
        f"GNSS prior + ICP ({'-'.join(f'{d:g}' for d in stages)} m)",
        prior_icp_method(stages, dim=cfg.voxel.dim),
    )


def prior_icp_method(stages: Sequence[float], iterations: int = 30, dim: int = 2) -> Method:
    """Point-to-point ICP on the raw points from the prior, coarse to fine (``stages``: the
    correspondence distances, m): the classical baseline a prior invites before any features."""

    def run(pair: ScanPair) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        T = pair.T_prior.copy()
        for d in stages:
            T = icp(
                pair.source.points,
                pair.target.points,
                T,
                IcpConfig(enabled=True, max_correspondence_distance=d, iterations=iterations),
                dim,
            )
        return T, np.zeros((0, dim)), np.zeros((0, dim))

    return run


def evaluate(
    method: Method,
    pairs: Sequence[ScanPair],
    cfg: DiregConfig,
    label: str = "eval",
    progress: bool = True,
) -> tuple[dict[str, float], list[PairRecord]]:
    """Score ``method`` on ``pairs`` (each must carry ``T_gt``) with the thresholds of ``cfg.eval``;
    clouds that do not fit the config's dimension are refused before any is scored."""
    for pair in pairs:
        for role, scan in (("source", pair.source), ("target", pair.target)):
            why = dimension_mismatch(scan.points, cfg.voxel.dim, cfg.voxel.voxel_size)
            if why:
                raise DiregInputError(f"pair {pair.name or '?'}: {role} cloud: {why}")
    records = []
    for pair in tqdm(pairs, desc=label, disable=not progress, leave=False):
        t0 = time.perf_counter()
        T, src_c, tgt_c = method(pair)
        dt = time.perf_counter() - t0
        ir = gt_inlier_ratio(pair, src_c, tgt_c, cfg.eval.fmr_inlier_distance)
        records.append(
            PairRecord(
                name=pair.name,
                T_est=T,
                T_gt=pair.T_gt,
                inlier_ratio=ir,
                runtime_s=dt,
                num_correspondences=len(src_c),
            )
        )
    return summarize(records, cfg.eval), records
