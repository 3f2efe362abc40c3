"""Node parameters: one dataclass per node holds every default, its type and its description.

``config/register_node.yaml`` and ``config/trainer_node.yaml`` mirror these defaults (a test checks
that they agree); the nodes declare their parameters from the dataclass with descriptors, and
``--help`` prints the same table without starting ROS. This module imports no rclpy at import time.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from direg_core.errors import ConfigError

P = TypeVar("P")


def _param(
    default: Any,
    description: str,
    *,
    choices: tuple[str, ...] = (),
    low: float | None = None,
    high: float | None = None,
    read_only: bool = False,
) -> Any:
    """A dataclass field carrying a ROS parameter descriptor's pieces in its metadata."""
    meta = {
        "description": description,
        "choices": choices,
        "low": low,
        "high": high,
        "read_only": read_only,
    }
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class RegisterNodeParams:
    """Parameters of ``register_node`` (topics are fixed relative names: remap them)."""

    checkpoint: str = _param(
        "",
        "DiReg checkpoint (.pt) to load at start; empty: wait for one on ~/checkpoint or ~/reload",
    )
    device: str = _param(
        "cpu",
        "torch device for the network; cuda falls back to cpu with a warning where CUDA is absent",
        choices=("cpu", "cuda"),
        read_only=True,
    )
    pairing: str = _param(
        "consecutive",
        "consecutive: topic 'points', each scan against the "
        "previous keyframe; synced: topics 'points_source' and "
        "'points_target' paired by header.stamp",
        choices=("consecutive", "synced"),
        read_only=True,
    )
    keyframe_distance_m: float = _param(
        2.0,
        "consecutive: a scan becomes the new keyframe after "
        "this much motion since the last one (0: every scan)",
        low=0.0,
        high=1000.0,
    )
    keyframe_angle_deg: float = _param(
        10.0, "consecutive: ... or after this much heading change", low=0.0, high=360.0
    )
    keyframe_reset_after_failures: int = _param(
        3,
        "consecutive: after this many failures in a row the current scan becomes the keyframe",
        low=1,
        high=1000,
    )
    sync_slop_s: float = _param(
        0.05, "synced: largest stamp difference of a source/target pair", low=0.0, high=10.0
    )
    sync_queue_size: int = _param(10, "synced: unmatched messages kept per topic", low=1, high=1000)
    use_initial_guess: bool = _param(
        False,
        "subscribe to 'initial_guess' (nav_msgs/Odometry, e.g. "
        "GNSS) and use it as the prior, as in training",
        read_only=True,
    )
    initial_guess_max_gap_s: float = _param(
        0.5,
        "largest distance in time from a scan stamp to the initial_guess messages used for it",
        low=0.0,
        high=60.0,
    )
    initial_guess_wait_s: float = _param(
        0.2,
        "how long a scan newer than every initial_guess "
        "(the newest within initial_guess_max_gap_s) waits "
        "for one at or after its stamp (the two topics race; "
        "else it takes the last guess, one period stale); "
        "0: no wait",
        low=0.0,
        high=5.0,
    )
    num_threads: int = _param(
        1,
        "torch / OpenMP threads of the network and solvers (1: a "
        "radar scan is too small to share; on 2 cores at 13 Hz 2 threads "
        "ran 57 ms per scan against 42 and dropped scans)",
        low=1,
        high=1024,
        read_only=True,
    )
    qos_reliability: str = _param(
        "sensor_data",
        "input QoS: sensor_data (best effort) or reliable (bag replay without drops)",
        choices=("sensor_data", "reliable"),
        read_only=True,
    )
    qos_depth: int = _param(5, "input queue depth (KEEP_LAST)", low=1, high=10000, read_only=True)
    sensor_frame: str = _param(
        "", "expected frame_id of the clouds; empty: the first cloud's frame, kept for the stream"
    )
    odom_frame: str = _param("odom", "frame of ~/odometry and of the TF parent")
    base_frame: str = _param("base_link", "child frame of ~/odometry and TF")
    base_from_sensor: list[float] = _param(
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        "mount of the sensor on the base, x y z roll pitch yaw (m, rad); used where TF does not "
        "know base_frame <- sensor_frame",
    )
    publish_tf: bool = _param(
        True, "broadcast odom -> base_frame through tf2_ros (where installed)"
    )
    diagnostics_period_s: float = _param(
        1.0, "period of /diagnostics (also sent when the level changes)", low=0.05, high=60.0
    )
    log_throttle_s: float = _param(
        5.0, "least time between two warnings of one kind in the log", low=0.0, high=3600.0
    )


@dataclass(frozen=True)
class ConfigOverride:
    """A registration setting the node may override, named by its config key (``ransac.*``)."""

    key: str
    type: type
    description: str


# Unset by default: the checkpoint's config decides, as it did in training and in `direg eval`.
REGISTRATION_OVERRIDES: tuple[ConfigOverride, ...] = (
    ConfigOverride(
        "registrar.min_points", int, "fewest voxels in each cloud to try a registration"
    ),
    ConfigOverride("registrar.min_inliers", int, "fewest inlier correspondences to accept a pose"),
    ConfigOverride("registrar.min_inlier_ratio", float, "lowest inlier ratio to accept a pose"),
    ConfigOverride(
        "registrar.max_ambiguity",
        float,
        "refuse a pose whose 2-D RANSAC found a "
        "rival pose with at least this fraction of its inliers (a slide along "
        "periodic structure); 0: off",
    ),
    ConfigOverride(
        "registrar.views",
        int,
        "register the source also turned by 360/views deg steps and keep the pose most views "
        "agree on (fewer slides, one forward and solve more per view); 1: once",
    ),
    ConfigOverride("ransac.iterations", int, "RANSAC hypotheses per pair"),
    ConfigOverride(
        "ransac.prior_sigma_m",
        float,
        "2-D RANSAC scores each pose by its inliers "
        "less 0.5 (d / sigma)^2, d how far it moves the sensor from where the guess "
        "put it (m, 1 sigma per axis; 0: inliers alone)",
    ),
    ConfigOverride(
        "ransac.max_correction_m",
        float,
        "2-D RANSAC keeps only poses within this distance of the guess (m; 0: global search)",
    ),
    ConfigOverride(
        "ransac.max_correction_deg",
        float,
        "2-D RANSAC keeps only poses within this angle of the guess (deg; 0: any)",
    ),
    ConfigOverride("matching.top_k", int, "candidate matches per voxel handed to RANSAC"),
    ConfigOverride("icp.enabled", bool, "point-to-point ICP after RANSAC"),
    ConfigOverride(
        "icp.max_correspondence_distance",
        float,
        "ICP pairs nearest points within this distance (m; radar: 1.0 = tau_1)",
    ),
)


@dataclass
class TrainerNodeParams:
    """Parameters of ``trainer_node``."""

    mode: str = _param(
        "offline",
        "offline: train on 'bags'; live: train on the scans arriving on "
        "'points' (with 'initial_guess' coarse poses)",
        choices=("offline", "live"),
        read_only=True,
    )
    bags: list[str] = _param(
        [],
        "offline: bag files or folders (rosbags: MCAP or sqlite3), or one scan store (direg index)",
        read_only=True,
    )
    config: str = _param(
        "",
        "DiReg YAML config file or preset name (paper, 3dmatch, oxford); "
        "empty: the built-in radar defaults",
        read_only=True,
    )
    overrides: list[str] = _param([], "config overrides, e.g. ['train.lr=0.05']", read_only=True)
    out_dir: str = _param("runs/trainer_node", "where checkpoints and logs go", read_only=True)
    device: str = _param(
        "cpu",
        "torch device (cuda falls back to cpu with a warning)",
        choices=("cpu", "cuda"),
        read_only=True,
    )
    checkpoint_every_steps: int = _param(
        200,
        "write and publish a checkpoint every this many "
        "optimizer steps (live: also re-mine the buffer)",
        low=1,
        high=10000000,
        read_only=True,
    )
    max_steps: int = _param(
        0,
        "stop after this many steps (0: the config's epochs decide)",
        low=0,
        high=100000000,
        read_only=True,
    )
    resume: bool = _param(True, "continue from the newest checkpoint in out_dir", read_only=True)
    nproc: int = _param(
        1,
        "offline: training processes; > 1 runs `direg train --nproc N` (torchrun ranks, DDP) as "
        "a child process group and publishes its checkpoints as they appear; 1: in this process",
        low=1,
        high=4096,
        read_only=True,
    )
    max_restarts: int = _param(
        0,
        "offline with nproc > 1: torchrun restarts the ranks from the last checkpoint this often "
        "after one fails",
        low=0,
        high=1000,
        read_only=True,
    )
    points_topic: str = _param("/radar/points", "offline: cloud topic in the bags", read_only=True)
    coarse_topic: str = _param(
        "/gnss/odom", "offline: coarse pose topic in the bags", read_only=True
    )
    buffer_size: int = _param(
        2000,
        "live: scans kept in the replay buffer (oldest dropped)",
        low=2,
        high=1000000,
        read_only=True,
    )
    min_pairs: int = _param(
        16, "live: pairs mined before training starts", low=1, high=1000000, read_only=True
    )
    live_gaps: list[int] = _param(
        [1, 3],
        "live: within-drive pairs, scan i+gap against scan i "
        "(cross-drive pairs come from data.mining as offline)",
        read_only=True,
    )
    keep_checkpoints: int = _param(
        3,
        "step-numbered checkpoints kept besides last.pt / best.pt",
        low=1,
        high=1000,
        read_only=True,
    )
    qos_reliability: str = _param(
        "sensor_data", "live input QoS", choices=("sensor_data", "reliable"), read_only=True
    )
    qos_depth: int = _param(10, "live input queue depth", low=1, high=10000, read_only=True)
    diagnostics_period_s: float = _param(1.0, "period of /diagnostics", low=0.05, high=60.0)


def declare_overrides(
    node: Any, overrides: tuple[ConfigOverride, ...] = REGISTRATION_OVERRIDES
) -> dict[str, Any]:
    """Declare each override as a typed parameter without a default; return ``{key: value}`` of
    those the user set (``-p ransac.prior_sigma_m:=2.0`` or a params file)."""
    from rcl_interfaces.msg import ParameterDescriptor, ParameterType
    from rclpy.parameter import Parameter

    kinds = {
        str: ParameterType.PARAMETER_STRING,
        bool: ParameterType.PARAMETER_BOOL,
        int: ParameterType.PARAMETER_INTEGER,
        float: ParameterType.PARAMETER_DOUBLE,
    }
    out: dict[str, Any] = {}
    for o in overrides:
        desc = ParameterDescriptor(
            name=o.key,
            type=kinds[o.type],
            read_only=True,
            description=o.description + " (unset: the checkpoint's)",
        )
        declared = node.declare_parameter(o.key, Parameter.Type(kinds[o.type]), desc)
        if declared.type_ != Parameter.Type.NOT_SET:
            value = declared.value
            out[o.key] = float(value) if o.type is float else value
    return out


def parameter_defaults(cls: type) -> dict[str, Any]:
    """``{name: default}`` of a parameter dataclass."""
    return dataclasses.asdict(cls())


def yaml_parameters(path: str | Path, node_name: str) -> dict[str, Any]:
    """The ``ros__parameters`` mapping of ``node_name`` in a ROS 2 parameter YAML file."""
    import yaml

    p = Path(path)
    data = yaml.safe_load(p.read_text()) or {}
    try:
        return dict(data[node_name]["ros__parameters"])
    except (KeyError, TypeError):
        raise ConfigError(f"{p}: no '{node_name}: ros__parameters:' mapping") from None


def _type_name(tp: Any) -> str:
    return {str: "string", bool: "bool", int: "integer", float: "double"}.get(tp) or (
        f"{_type_name(typing.get_args(tp)[0])}[]" if typing.get_origin(tp) is list else str(tp)
    )


def help_text(cls: type, node_name: str, summary: str) -> str:
    """A ``--help`` page listing every parameter with type, default, range and description."""
    hints = typing.get_type_hints(cls)
    lines = [
        summary,
        "",
        f"usage: ros2 run direg_ros {node_name} [--ros-args -p NAME:=VALUE ... "
        f"--params-file config/{node_name}.yaml]",
        "",
        "parameters:",
    ]
    for f in dataclasses.fields(cls):
        m = f.metadata
        default = getattr(cls(), f.name)
        extra = []
        if m["choices"]:
            extra.append("one of " + "|".join(m["choices"]))
        if m["low"] is not None:
            extra.append(f"range [{m['low']}, {m['high']}]")
        if m["read_only"]:
            extra.append("read-only")
        lines.append(
            f"  {f.name} ({_type_name(hints[f.name])}, default {default!r}"
            + (", " + ", ".join(extra) if extra else "")
            + ")"
        )
        lines.append(f"      {m['description']}")
    if cls is RegisterNodeParams:
        lines += [
            "",
            "registration settings (unset: the checkpoint's config, as in training and "
            "`direg eval`; set one to override it, e.g. -p ransac.prior_sigma_m:=2.0):",
        ]
        for o in REGISTRATION_OVERRIDES:
            lines += [f"  {o.key} ({_type_name(o.type)}, read-only)", f"      {o.description}"]
    return "\n".join(lines)


def declare_parameters(node: Any, cls: type[P]) -> P:
    """Declare every field of ``cls`` on an rclpy node with a descriptor; return the values.

    Values that break a descriptor's choices raise ``ConfigError`` naming the parameter (ranges are
    enforced by rclpy itself through the descriptor).
    """
    from rcl_interfaces.msg import (
        FloatingPointRange,
        IntegerRange,
        ParameterDescriptor,
        ParameterType,
    )

    kinds = {
        str: ParameterType.PARAMETER_STRING,
        bool: ParameterType.PARAMETER_BOOL,
        int: ParameterType.PARAMETER_INTEGER,
        float: ParameterType.PARAMETER_DOUBLE,
    }
    arrays = {
        str: ParameterType.PARAMETER_STRING_ARRAY,
        float: ParameterType.PARAMETER_DOUBLE_ARRAY,
        int: ParameterType.PARAMETER_INTEGER_ARRAY,
    }
    hints = typing.get_type_hints(cls)
    defaults = cls()
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        tp, m = hints[f.name], f.metadata
        kind = arrays[typing.get_args(tp)[0]] if typing.get_origin(tp) is list else kinds[tp]
        desc = ParameterDescriptor(
            name=f.name, type=kind, description=m["description"], read_only=m["read_only"]
        )
        if m["choices"]:
            desc.additional_constraints = "one of " + ", ".join(m["choices"])
        if m["low"] is not None and tp is float:
            desc.floating_point_range = [
                FloatingPointRange(from_value=float(m["low"]), to_value=float(m["high"]))
            ]
        elif m["low"] is not None and tp is int:
            desc.integer_range = [
                IntegerRange(from_value=int(m["low"]), to_value=int(m["high"]), step=1)
            ]
        default = getattr(defaults, f.name)
        if isinstance(default, list) and not default:
            # rclpy types an empty list as a byte array; declare the array type itself instead.
            from rclpy.parameter import Parameter

            declared = node.declare_parameter(f.name, Parameter.Type(kind), desc)
            value = declared.value if declared.type_ != Parameter.Type.NOT_SET else []
        else:
            value = node.declare_parameter(f.name, default, desc).value
        if m["choices"] and value not in m["choices"]:
            raise ConfigError(f"parameter {f.name}={value!r} is not one of {list(m['choices'])}")
        values[f.name] = (
            list(value)
            if isinstance(value, (list, tuple)) or (typing.get_origin(tp) is list)
            else value
        )
    return cls(**values)
