"""register_node's model loading: the checkpoint's own registration settings reach the Registrar,
and only what the node's user set overrides them (by the config's names)."""

from __future__ import annotations

from pathlib import Path

import pytest
from ros_support import write_untrained_checkpoint

from direg_core.config import DiregConfig
from direg_core.errors import DiregInputError
from direg_ros.model_loading import load_registrar


def _radar_cfg() -> DiregConfig:
    cfg = DiregConfig()
    cfg.model.encoder_channels, cfg.model.decoder_channels = [4, 8, 8, 8], [8, 8, 8, 8]
    cfg.model.out_channels = 8
    cfg.ransac.iterations = 200
    return cfg


def _three_d_cfg() -> DiregConfig:
    cfg = _radar_cfg()
    cfg.voxel.dim, cfg.voxel.voxel_size = 3, 0.05
    cfg.voxel.feature_fields, cfg.voxel.feature_offset, cfg.voxel.feature_scale = [], [], []
    cfg.ransac.prior_sigma_m, cfg.train.rival_negatives = 0.0, False
    return cfg


def test_no_override_registers_with_the_checkpoint_settings(tmp_path: Path) -> None:
    # The bug this guards: the node's own defaults (min_inlier_ratio 0.05, prior_sigma_m 0)
    # replaced the checkpoint's (0.0, 4 m), and most radar poses were refused.
    cfg = _radar_cfg()
    cfg.registrar.min_inliers, cfg.ransac.prior_sigma_m, cfg.icp.enabled = 4, 3.5, True
    ckpt = write_untrained_checkpoint(tmp_path / "m.pt", step=3, cfg=cfg)
    loaded = load_registrar(str(ckpt), "cpu").registrar.cfg
    assert (loaded.registrar, loaded.ransac, loaded.icp, loaded.matching) == (
        cfg.registrar,
        cfg.ransac,
        cfg.icp,
        cfg.matching,
    )


def test_set_parameters_override_the_checkpoint_config(tmp_path: Path) -> None:
    ckpt = write_untrained_checkpoint(tmp_path / "m.pt", step=3, cfg=_radar_cfg())
    overrides = {
        "registrar.min_inliers": 7,
        "ransac.max_correction_m": 2.0,
        "ransac.max_correction_deg": 3.0,
        "icp.enabled": True,
        "icp.max_correspondence_distance": 1.0,
        "registrar.max_ambiguity": 0.8,
        "ransac.prior_sigma_m": 2.0,
    }
    cfg = load_registrar(str(ckpt), "cpu", overrides).registrar.cfg
    assert cfg.registrar.min_inliers == 7 and cfg.registrar.max_ambiguity == 0.8
    assert (cfg.ransac.max_correction_m, cfg.ransac.max_correction_deg) == (2.0, 3.0)
    assert cfg.ransac.prior_sigma_m == 2.0
    assert cfg.icp.enabled and cfg.icp.max_correspondence_distance == 1.0
    assert cfg.registrar.min_inlier_ratio == _radar_cfg().registrar.min_inlier_ratio  # not set


@pytest.mark.parametrize(
    "override, name",
    [
        ({"ransac.max_correction_m": 1.0}, "max_correction"),
        ({"registrar.max_ambiguity": 0.8}, "max_ambiguity"),
        ({"ransac.prior_sigma_m": 4.0}, "prior_sigma_m"),
        ({"ransac.no_such_option": 1.0}, r"ransac\.no_such_option"),
    ],
)
def test_an_override_that_does_not_fit_the_checkpoint_is_refused_by_name(
    tmp_path: Path, override: dict, name: str
) -> None:
    ckpt = write_untrained_checkpoint(tmp_path / "m3.pt", step=1, cfg=_three_d_cfg())
    with pytest.raises(DiregInputError, match=name):
        load_registrar(str(ckpt), "cpu", override)


def test_the_nodes_registrar_reuses_the_keyframes_features(tmp_path: Path, forwarded) -> None:
    # register_node registers each new scan to its keyframe: the keyframe's features (and the
    # previous scan's, which becomes the next keyframe) are computed once, not once per pair.
    from direg_core.transforms import se2
    from direg_ros.model_loading import probe_scan

    ckpt = write_untrained_checkpoint(tmp_path / "m.pt", step=3, cfg=_radar_cfg())
    registrar = load_registrar(str(ckpt), "cpu").registrar
    keyframe, scans = probe_scan(("rcs",)), [probe_scan(("rcs",)) for _ in range(3)]
    forwarded.clear()  # the dry run's
    for scan in scans:
        registrar.register(scan, keyframe, se2(0.5, 0.0, 0.0))
    assert forwarded == [2, 1, 1]
