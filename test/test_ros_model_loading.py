"""register_node's model loading: the node's gates and ICP refinement reach the Registrar."""
from __future__ import annotations

from pathlib import Path

import pytest
from ros_support import write_untrained_checkpoint

from direg_core.config import DiregConfig
from direg_core.errors import DiregInputError
from direg_ros.model_loading import load_registrar
from direg_ros.params import RegisterNodeParams


def _radar_cfg() -> DiregConfig:
    cfg = DiregConfig()
    cfg.model.encoder_channels, cfg.model.decoder_channels = [4, 8, 8, 8], [8, 8, 8, 8]
    cfg.model.out_channels = 8
    cfg.ransac.iterations = 200
    return cfg


def test_node_parameters_override_the_checkpoint_config(tmp_path: Path) -> None:
    ckpt = write_untrained_checkpoint(tmp_path / "m.pt", step=3, cfg=_radar_cfg())
    params = RegisterNodeParams(min_inliers=7, max_correction_m=2.0, max_correction_deg=3.0,
                                icp_max_distance_m=1.0, max_ambiguity=0.8, prior_sigma_m=4.0)
    cfg = load_registrar(str(ckpt), "cpu", params).registrar.cfg
    assert cfg.registrar.min_inliers == 7 and cfg.registrar.max_ambiguity == 0.8
    assert (cfg.ransac.max_correction_m, cfg.ransac.max_correction_deg) == (2.0, 3.0)
    assert cfg.ransac.prior_sigma_m == 4.0
    assert cfg.icp.enabled and cfg.icp.max_correspondence_distance == 1.0


def test_icp_zero_keeps_the_checkpoint_setting(tmp_path: Path) -> None:
    cfg = _radar_cfg()
    ckpt = write_untrained_checkpoint(tmp_path / "m.pt", step=3, cfg=cfg)
    loaded = load_registrar(str(ckpt), "cpu", RegisterNodeParams()).registrar.cfg
    assert loaded.icp.enabled is cfg.icp.enabled


def test_a_2d_gate_on_a_3d_checkpoint_is_refused_by_name(tmp_path: Path) -> None:
    cfg = _radar_cfg()
    cfg.voxel.dim, cfg.voxel.voxel_size = 3, 0.05
    ckpt = write_untrained_checkpoint(tmp_path / "m3.pt", step=1, cfg=cfg)
    with pytest.raises(DiregInputError, match="max_correction"):
        load_registrar(str(ckpt), "cpu", RegisterNodeParams(max_correction_m=1.0))
    with pytest.raises(DiregInputError, match="max_ambiguity"):
        load_registrar(str(ckpt), "cpu", RegisterNodeParams(max_ambiguity=0.8))
    with pytest.raises(DiregInputError, match="prior_sigma_m"):
        load_registrar(str(ckpt), "cpu", RegisterNodeParams(prior_sigma_m=4.0))
