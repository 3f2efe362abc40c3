"""Typed YAML configuration: the shipped files load, bad keys / types / combinations are refused
with a message naming the option."""

from __future__ import annotations

from pathlib import Path

import pytest

from direg_core.config import DiregConfig
from direg_core.config_io import from_dict, load_config, parse_override, to_dict
from direg_core.errors import ConfigError

CONFIG = Path(__file__).resolve().parents[1] / "config"


@pytest.mark.parametrize("name", ["paper", "3dmatch", "oxford", "wide"])
def test_shipped_presets_load_by_name_and_by_path(name):
    cfg = load_config(name)
    assert cfg.voxel.dim in (2, 3)
    assert load_config(CONFIG / f"{name}.yaml") == cfg == load_config(f"{name}.yaml")


def test_the_wide_preset_changes_only_the_network_widths_and_builds_fcgfs_network():
    from direg_core.model import build_model

    wide, default = load_config("wide"), DiregConfig()
    assert (wide.model.encoder_channels, wide.model.decoder_channels) == (
        [32, 64, 128, 256],
        [64, 64, 64, 128],
    )
    widths = {"encoder_channels": None, "decoder_channels": None}
    assert {**to_dict(wide)["model"], **widths} == {**to_dict(default)["model"], **widths}
    assert {k: v for k, v in to_dict(wide).items() if k != "model"} == {
        k: v for k, v in to_dict(default).items() if k != "model"
    }
    model = build_model(wide)
    assert model.enc4.conv.weight.shape[2] == 256 and model.final.weight.shape[1] == 64
    assert sum(p.numel() for p in build_model(default).parameters()) < 0.4 * sum(
        p.numel() for p in model.parameters()
    )
    # The paper's and the 3-D presets keep FCGF's widths, which their figures were measured with.
    for name in ("paper", "3dmatch"):
        assert load_config(name).model == wide.model


def test_defaults_are_the_product_radar_setting():
    # What `direg train` runs with no file: the settings behind the README's figures.
    c = DiregConfig()
    assert (c.voxel.dim, c.voxel.voxel_size, c.ransac.iterations) == (2, 0.5, 5000)
    assert not c.icp.enabled
    assert (c.matching.top_k, c.ransac.refine_thresholds, c.ransac.prior_sigma_m) == (
        12,
        [1.0, 0.5],
        4.0,
    )
    t = c.train
    assert (t.lr, t.momentum, t.weight_decay, t.lr_decay, t.batch_size) == (0.3, 0.8, 1e-4, 0.99, 8)
    assert (t.label_max_cycle_m, t.label_max_cycle_deg, t.label_pool) == (1.0, 2.0, 3)
    assert (t.rival_negatives, t.rival_weight, t.overlap_teacher) == (True, 2.0, True)
    assert (t.teacher_top_k, t.teacher_refine_thresholds) == (1, [1.0])
    assert t.num_threads == 0  # automatic split of the cores (direg_core.threads)
    m = c.model  # narrower than FCGF at strides 4 and 8 (config/wide.yaml: FCGF's widths)
    assert (m.encoder_channels, m.decoder_channels) == ([32, 64, 64, 128], [64, 64, 64, 64])


def test_paper_preset_holds_the_paper_settings():
    radar, match = load_config("paper"), load_config("3dmatch")
    assert (radar.voxel.dim, radar.voxel.voxel_size, radar.ransac.iterations) == (2, 0.5, 5000)
    assert (radar.matching.top_k, radar.ransac.refine_thresholds, radar.ransac.prior_sigma_m) == (
        1,
        [1.0],
        0.0,
    )
    t = radar.train
    assert (t.lr, t.momentum, t.weight_decay, t.lr_decay, t.batch_size) == (0.1, 0.8, 1e-4, 0.99, 8)
    assert (t.num_pos_per_batch, t.num_neg_per_batch, t.pos_margin, t.neg_margin) == (
        1024,
        256,
        0.1,
        1.4,
    )
    # the paper's teacher: every label used, one batch per step, in the paper's order
    assert (t.min_label_inlier_ratio, t.label_max_cycle_m, t.label_max_cycle_deg, t.label_pool) == (
        0,
        0,
        0,
        1,
    )
    assert (t.label_max_ambiguity, t.rival_negatives, t.overlap_teacher) == (0, False, False)
    assert (match.voxel.dim, match.voxel.voxel_size, match.ransac.iterations) == (3, 0.05, 10000)
    assert match.icp.enabled and match.icp.max_correspondence_distance == pytest.approx(0.07)
    assert (match.eval.rte_threshold, match.eval.rre_threshold_deg) == (0.3, 15.0)


def test_an_unknown_preset_or_a_missing_file_is_an_error_naming_the_presets(tmp_path):
    # No silent fallback to the defaults (an installed direg once trained with other values).
    presets = r"radar.*presets \['3dmatch', 'oxford', 'paper', 'wide'\]"
    with pytest.raises(ConfigError, match=presets):
        load_config("radar")
    with pytest.raises(ConfigError, match="nope.yaml"):
        load_config(tmp_path / "nope.yaml")


def test_to_yaml_gives_the_same_config_back(tmp_path):
    from direg_core.config_io import to_yaml

    cfg = load_config("paper", parse_override("train.lr=0.07"))
    f = tmp_path / "dumped.yaml"
    f.write_text(to_yaml(cfg))
    assert load_config(f) == cfg
    assert "top_k: 1" in f.read_text() and "refine_thresholds: [1.0]" in f.read_text()


def test_with_overrides_applies_dotted_keys_and_validates():
    from direg_core.config_io import with_overrides

    cfg = with_overrides(DiregConfig(), {"ransac.prior_sigma_m": 2.0, "icp.enabled": True})
    assert cfg.ransac.prior_sigma_m == 2.0 and cfg.icp.enabled
    with pytest.raises(ConfigError, match=r"ransac\.prior_sgima"):
        with_overrides(DiregConfig(), {"ransac.prior_sgima": 1.0})
    three_d = load_config("3dmatch")
    with pytest.raises(ConfigError, match="ransac.prior_sigma_m"):
        with_overrides(three_d, {"ransac.prior_sigma_m": 4.0})


def test_defaults_round_trip_through_a_dict():
    cfg = DiregConfig()
    assert from_dict(DiregConfig, to_dict(cfg)) == cfg


def test_unknown_key_is_named_with_its_path():
    with pytest.raises(ConfigError, match=r"train\.learning_rate"):
        load_config(overrides={"train": {"learning_rate": 0.1}})


def test_wrong_type_is_named_with_its_path():
    with pytest.raises(ConfigError, match=r"train\.lr"):
        load_config(overrides={"train": {"lr": "fast"}})
    with pytest.raises(ConfigError, match=r"train\.mode"):
        load_config(overrides={"train": {"mode": "magic"}})


def test_override_syntax():
    assert parse_override("train.lr=0.05") == {"train": {"lr": 0.05}}
    assert load_config(None, parse_override("ransac.iterations=100")).ransac.iterations == 100
    with pytest.raises(ConfigError, match="key.path=value"):
        parse_override("train.lr")


def test_missing_and_malformed_files_are_named(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("voxel: [1, 2\n")
    with pytest.raises(ConfigError, match="bad.yaml"):
        load_config(bad)


@pytest.mark.parametrize(
    "override, match",
    [
        ({"voxel": {"voxel_size": 0.0}}, "voxel.voxel_size"),
        ({"voxel": {"feature_scale": [0.0]}}, "feature_scale"),
        ({"voxel": {"feature_fields": ["rcs", "v_r"]}}, "feature_offset"),
        ({"ransac": {"iterations": 0}}, "ransac.iterations"),
        ({"train": {"batch_size": 0}}, "train.batch_size"),
        ({"train": {"ema_start": 0.99, "ema_end": 0.9}}, "ema_start"),
        ({"ransac": {"max_correction_m": -1.0}}, "max_correction_m"),
        (
            {"voxel": {"dim": 3}, "ransac": {"max_correction_deg": 5.0, "prior_sigma_m": 0.0}},
            "max_correction_deg gate the 2-D RANSAC only",
        ),
        ({"ransac": {"prior_sigma_m": -1.0}}, "ransac.prior_sigma_m"),
        ({"voxel": {"dim": 3}, "ransac": {"prior_sigma_m": 4.0}}, "ransac.prior_sigma_m"),
        ({"train": {"label_pool": 0}}, "train.label_pool"),
        ({"train": {"label_max_cycle_deg": -1.0}}, "label_max_cycle"),
        ({"train": {"label_max_ambiguity": 1.5}}, "train.label_max_ambiguity"),
        (
            {
                "voxel": {"dim": 3},
                "ransac": {"prior_sigma_m": 0.0},
                "train": {"label_max_ambiguity": 0.8, "rival_negatives": False},
            },
            "train.label_max_ambiguity",
        ),
        ({"ransac": {"distinct_m": 0.0}}, "ransac.distinct_m"),
        (
            {
                "voxel": {"dim": 3},
                "ransac": {"prior_sigma_m": 0.0},
                "train": {"rival_negatives": True},
            },
            "train.rival_negatives",
        ),
        ({"ransac": {"num_rivals": -1}}, "ransac.num_rivals"),
        ({"train": {"rival_weight": -1.0}}, "train.rival_weight"),
        ({"ransac": {"num_rivals": 0}, "train": {"rival_negatives": True}}, "ransac.num_rivals"),
        ({"registrar": {"max_ambiguity": -0.1}}, "registrar.max_ambiguity"),
        (
            {
                "voxel": {"dim": 3},
                "ransac": {"prior_sigma_m": 0.0},
                "train": {"rival_negatives": False},
                "registrar": {"max_ambiguity": 0.8},
            },
            "registrar.max_ambiguity",
        ),
    ],
)
def test_cross_field_checks_name_the_option(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config(overrides=override)


@pytest.mark.parametrize("value", [[3.0], [10.0, 3.0], [-1.0, 2.0]])
def test_a_stop_duration_that_is_not_min_max_is_an_error_naming_it(value):
    with pytest.raises(ConfigError, match=r"sim.fleet.stop_duration needs \[min, max\]"):
        load_config(None, {"sim": {"fleet": {"stop_duration": value}}})


def test_the_config_option_help_lists_every_shipped_preset(capsys):
    # The list comes from config/, so a new preset never goes missing from --help.
    from direg_core.cli import main
    from direg_core.presets import preset_names

    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "wide" in preset_names()
    assert ", ".join(preset_names()) in out
