"""Parameter defaults: one dataclass per node, mirrored by config/*.yaml, declared on real nodes."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import pytest
from ros_support import ros_domain  # noqa: F401  (fixture)

from direg_ros.params import (
    RegisterNodeParams,
    TrainerNodeParams,
    parameter_defaults,
    yaml_parameters,
)

REPO = Path(__file__).resolve().parents[1]
NODES = [(RegisterNodeParams, "register_node"), (TrainerNodeParams, "trainer_node")]


@pytest.mark.parametrize("cls,name", NODES)
def test_yaml_mirrors_dataclass_defaults(cls: type, name: str) -> None:
    from_yaml = yaml_parameters(REPO / "config" / f"{name}.yaml", name)
    defaults = parameter_defaults(cls)
    assert sorted(from_yaml) == sorted(defaults), "config/*.yaml and params.py name different keys"
    for k, v in defaults.items():
        assert from_yaml[k] == v and type(from_yaml[k]) is type(v), (
            f"{name}.{k}: yaml {from_yaml[k]!r} != dataclass {v!r}"
        )


@pytest.mark.parametrize("cls,name", NODES)
def test_every_parameter_has_a_description(cls: type, name: str) -> None:
    for f in dataclasses.fields(cls):
        assert len(f.metadata["description"]) > 10, f"{name}.{f.name} lacks a description"


@pytest.mark.parametrize("module", ["direg_ros.register_node", "direg_ros.trainer_node"])
def test_help_prints_parameters_without_ros(module: str) -> None:
    # No ROS environment at all: --help must not need one (nor start a node).
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("AMENT_PREFIX_PATH", "RMW_IMPLEMENTATION", "ROS_DOMAIN_ID")
    }
    out = subprocess.run(
        [sys.executable, "-m", module, "--help"],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    cls = RegisterNodeParams if "register" in module else TrainerNodeParams
    for f in dataclasses.fields(cls):
        assert f"  {f.name} (" in out.stdout


def test_declared_parameters_match_and_yaml_overrides(ros_domain: int) -> None:
    import rclpy
    from rcl_interfaces.msg import ParameterType

    from direg_ros.params import declare_parameters

    ctx = rclpy.Context()
    rclpy.init(
        context=ctx,
        domain_id=ros_domain,
        args=[
            "x",
            "--ros-args",
            "--params-file",
            str(REPO / "config" / "register_node.yaml"),
            "-p",
            "keyframe_distance_m:=3.5",
            "-p",
            "pairing:=synced",
        ],
    )
    try:
        node = rclpy.create_node("register_node", context=ctx)
        p = declare_parameters(node, RegisterNodeParams)
        assert p.keyframe_distance_m == 3.5 and p.pairing == "synced"
        assert (
            dataclasses.replace(p, keyframe_distance_m=2.0, pairing="consecutive")
            == RegisterNodeParams()
        )
        d = node.describe_parameter("keyframe_distance_m")
        assert d.type == ParameterType.PARAMETER_DOUBLE and d.floating_point_range
        assert node.describe_parameter("pairing").read_only
        # Ranges hold at run time too.
        from rclpy.parameter import Parameter

        res = node.set_parameters([Parameter("keyframe_distance_m", value=-1.0)])
        assert not res[0].successful
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_bad_choice_is_refused_by_name(ros_domain: int) -> None:
    import rclpy

    from direg_core.errors import ConfigError
    from direg_ros.params import declare_parameters

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=ros_domain, args=["x", "--ros-args", "-p", "pairing:=pairs"])
    try:
        node = rclpy.create_node("register_node", context=ctx)
        with pytest.raises(ConfigError, match="pairing"):
            declare_parameters(node, RegisterNodeParams)
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_registration_overrides_are_unset_unless_given(ros_domain: int) -> None:
    import rclpy

    from direg_ros.params import declare_overrides

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=ros_domain, args=["x"])
    try:
        node = rclpy.create_node("register_node", context=ctx)
        assert declare_overrides(node) == {}  # the checkpoint's settings, untouched
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_odometry_recipe_file_sets_known_parameters_by_config_names(ros_domain: int) -> None:
    import rclpy

    from direg_core.presets import node_parameters
    from direg_ros.params import REGISTRATION_OVERRIDES, declare_overrides, declare_parameters

    recipe = node_parameters("register_node_odometry.yaml")
    known = set(parameter_defaults(RegisterNodeParams)) | {o.key for o in REGISTRATION_OVERRIDES}
    assert set(recipe) <= known, f"unknown parameters in the recipe: {set(recipe) - known}"
    ctx = rclpy.Context()
    rclpy.init(
        context=ctx,
        domain_id=ros_domain,
        args=[
            "x",
            "--ros-args",
            "--params-file",
            str(REPO / "config" / "register_node_odometry.yaml"),
            "-p",
            "ransac.max_correction_m:=1.5",
        ],
    )
    try:
        node = rclpy.create_node("register_node", context=ctx)
        p = declare_parameters(node, RegisterNodeParams)
        got = declare_overrides(node)
        assert p.use_initial_guess and p.keyframe_distance_m == 0.0
        assert got["ransac.max_correction_m"] == 1.5  # -p wins over the file
        assert got["icp.enabled"] is True and got["registrar.min_inliers"] == 5
        assert "ransac.prior_sigma_m" not in got  # the checkpoint's
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_help_lists_the_registration_overrides() -> None:
    from direg_ros.params import REGISTRATION_OVERRIDES, help_text

    text = help_text(RegisterNodeParams, "register_node", "summary")
    for o in REGISTRATION_OVERRIDES:
        assert f"  {o.key} (" in text
