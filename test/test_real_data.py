"""End-to-end checks on the real data in ../shared/data (skipped where it is absent).

Fast (each well under 20 s on 2 busy cores): the Oxford radar pairs register under their composed
GT, the 3DMatch demo GT aligns its fragments, and the network paths (Registrar, one direg step)
run on real clouds with a freshly built model.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from direg_core.config import IcpConfig
from direg_core.config_io import load_config
from direg_core.evaluation.baselines import fpfh_register
from direg_core.evaluation.metrics import rre_deg, rte
from direg_core.io.datasets.oxford import load_oxford_scans, oxford_pairs
from direg_core.io.datasets.threedmatch import load_demo_pairs
from direg_core.model import build_model
from direg_core.registrar import Registrar
from direg_core.solvers.icp import icp
from direg_core.sources import training_pairs
from direg_core.transforms import apply, invert, is_rigid
from direg_core.voxelize import input_features

REPO = Path(__file__).resolve().parents[1]
OXFORD = "oxford_radar_robotcar_tiny"
DEMO = "3dmatch_demo_pairs"


def _oxford_cfg(shared_data: Path, **train):
    return load_config(
        REPO / "config" / "oxford.yaml",
        {"data": {"paths": [str(shared_data / OXFORD)]}, "train": train}
        if train
        else {"data": {"paths": [str(shared_data / OXFORD)]}},
    )


def test_oxford_config_and_sources(shared_data: Path) -> None:
    cfg = _oxford_cfg(shared_data)
    assert (cfg.voxel.dim, cfg.voxel.voxel_size, cfg.voxel.feature_fields) == (2, 0.5, ["rcs"])
    splits = training_pairs(cfg)
    assert len(splits["train"]) == 27  # 11 scans, gaps 1..3: 10 + 9 + 8
    for p in splits["train"]:
        np.testing.assert_array_equal(p.T_prior, np.eye(4))  # no GNSS: identity priors
        assert p.T_gt is not None
    # Power 60..136 lands in a unit-scale range after the config's offset / scale.
    f = input_features(splits["train"][0].source, cfg.voxel)
    assert f.shape[1] == 1 and -3.0 < f.min() < -1.0 and 1.0 < f.max() < 3.0


def test_oxford_fpfh_registers_consecutive_pairs(shared_data: Path) -> None:
    cfg = _oxford_cfg(shared_data)
    pairs = oxford_pairs(load_oxford_scans(shared_data / OXFORD), max_gap=1)
    ok = 0
    for p in pairs:
        res = fpfh_register(
            p.source.points,
            p.target.points,
            2,
            cfg.voxel.voxel_size,
            cfg.ransac,
            cfg.icp,
            T_prior=p.T_prior,
        )
        ok += rte(res.T, p.T_gt) < 1.0 and rre_deg(res.T, p.T_gt) < 2.0
        # identity is 2-3 m off, so success is not the prior's
        assert rte(p.T_prior, p.T_gt) > 1.5
    assert ok >= 7, f"FPFH + RANSAC registered only {ok}/10 consecutive Oxford pairs (loose bound)"


def test_oxford_gt_is_an_icp_fixed_point(shared_data: Path) -> None:
    """The composed GT aligns the scans: ICP started at GT (gap 1 and the composed gap 3) stays."""
    pairs = oxford_pairs(load_oxford_scans(shared_data / OXFORD), max_gap=3)
    cfg = IcpConfig(enabled=True, max_correspondence_distance=1.0, iterations=30)
    for p in (pairs[0], pairs[9], pairs[-1]):
        T = icp(p.source.points, p.target.points, p.T_gt, cfg, 2)
        assert rte(T, p.T_gt) < 0.3 and rre_deg(T, p.T_gt) < 0.5, p.name


def test_oxford_direg_step_runs(shared_data: Path, tmp_path: Path) -> None:
    """One unsupervised step on real radar pairs without GT, then the checkpoint registers one."""
    from direg_core.training.checkpoint import load_model_for_inference
    from direg_core.training.trainer import Trainer

    cfg = _oxford_cfg(
        shared_data,
        max_steps=1,
        batch_size=2,
        val_pairs=1,
        checkpoint_every_steps=100,
        num_threads=1,
    )
    scans = [replace(s, T_map_from_sensor_gt=None) for s in load_oxford_scans(shared_data / OXFORD)]
    pairs = oxford_pairs(scans, max_gap=1)[:2]
    assert all(p.T_gt is None for p in pairs)
    torch.manual_seed(0)
    res = Trainer(cfg, pairs, pairs[:1], tmp_path).fit(progress=False)
    assert res.steps == 1 and res.last_checkpoint.is_file()
    _, model = load_model_for_inference(res.last_checkpoint)
    reg = Registrar(cfg, model, "cpu").register(pairs[0].source, pairs[0].target)
    assert reg.ok and np.all(np.isfinite(reg.T_target_from_source))


def test_3dmatch_demo_gt_aligns(shared_data: Path) -> None:
    for p in load_demo_pairs(shared_data / DEMO):
        tgt = p.target.points
        rng = np.random.default_rng(0)
        src = p.source.points[rng.choice(len(p.source), min(5000, len(p.source)), replace=False)]
        tree = cKDTree(tgt)

        def near(T: np.ndarray, tree: cKDTree = tree, src: np.ndarray = src) -> float:
            return float(
                np.mean(tree.query(apply(T, src), distance_upper_bound=0.0375)[0] < 0.0375)
            )

        # PROVENANCE.md: ~40 % (0/6), ~22 % (21/34), ~30 % (0/7) within 3.75 cm under GT; these
        # fragments are partly aligned already (4-14 % under identity), the inverse GT is worse.
        near_gt, near_id, near_inv = near(p.T_gt), near(np.eye(4)), near(invert(p.T_gt))
        assert near_gt > 0.15 and near_gt > 2 * max(near_id, near_inv), (
            p.name,
            near_gt,
            near_id,
            near_inv,
        )
        # gt.log rotations are stored to ~1e-4 and are not exactly orthonormal (det 0.9997-0.9999)
        assert is_rigid(p.T_gt, atol=1e-3)


def test_registrar_on_3dmatch_fragment(shared_data: Path) -> None:
    cfg = load_config(REPO / "config" / "3dmatch.yaml", {"ransac": {"iterations": 2000}})
    pair = load_demo_pairs(shared_data / DEMO, names=["geotransformer_redkitchen_0_6"])[0]
    torch.manual_seed(0)
    reg = Registrar(cfg, build_model(cfg).eval(), "cpu").register(
        pair.source, pair.target, pair.T_prior
    )
    assert reg.source_voxels is not None and 3000 < len(reg.source_voxels) < 6000  # 5 cm voxels
    assert reg.source_voxels.points.shape[1] == 3
    assert reg.num_correspondences == len(reg.source_voxels)
    assert is_rigid(reg.T_target_from_source) and 0.0 <= reg.inlier_ratio <= 1.0
    assert set(reg.timings) == {"network", "matching", "solver"}


@pytest.mark.parametrize("name", ["geotransformer_redkitchen_0_6"])
def test_3dmatch_fpfh_registers_easy_pair(shared_data: Path, name: str) -> None:
    """FPFH + RANSAC (10k) + ICP registers the 35 %-overlap 3DMatch pair (RR thresholds)."""
    cfg = load_config(REPO / "config" / "3dmatch.yaml")
    p = load_demo_pairs(shared_data / DEMO, names=[name])[0]
    res = fpfh_register(
        p.source.points,
        p.target.points,
        3,
        cfg.voxel.voxel_size,
        cfg.ransac,
        cfg.icp,
        T_prior=p.T_prior,
    )
    assert (
        rte(res.T, p.T_gt) < cfg.eval.rte_threshold
        and rre_deg(res.T, p.T_gt) < cfg.eval.rre_threshold_deg
    )
