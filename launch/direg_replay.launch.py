"""Bag replay: register_node and trainer_node (live) fed by `direg play` or `ros2 bag play`.

    ros2 launch direg_ros direg_replay.launch.py bag:=/data/drive_0 checkpoint:=/models/best.pt

Both nodes take their defaults from share/direg_ros/config/*.yaml; the launch arguments override
the few a replay needs. The replay uses reliable QoS (no scan lost) and /clock (use_sim_time).
With `player:=none` nothing is played: start `ros2 bag play BAG --clock` yourself.
"""

from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.conditions import IfCondition, LaunchConfigurationEquals
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory("direg_ros")
    arg = LaunchConfiguration
    args = [
        DeclareLaunchArgument("bag", description="bag file or folder to replay"),
        DeclareLaunchArgument(
            "checkpoint",
            default_value="",
            description="register_node checkpoint (empty: take the trainer's)",
        ),
        DeclareLaunchArgument("points_topic", default_value="/radar/points"),
        DeclareLaunchArgument("initial_guess_topic", default_value="/gnss/odom"),
        DeclareLaunchArgument("rate", default_value="1.0", description="replay rate factor"),
        DeclareLaunchArgument(
            "player",
            default_value="direg",
            description="direg (direg play), ros2 (ros2 bag play) or none",
        ),
        DeclareLaunchArgument(
            "train", default_value="true", description="also start trainer_node in live mode"
        ),
        DeclareLaunchArgument("out_dir", default_value="runs/replay"),
    ]
    remaps = [("points", arg("points_topic")), ("initial_guess", arg("initial_guess_topic"))]
    register = Node(
        package="direg_ros",
        executable="register_node",
        name="register_node",
        output="screen",
        parameters=[
            os.path.join(share, "config", "register_node.yaml"),
            {
                "checkpoint": arg("checkpoint"),
                "qos_reliability": "reliable",
                "qos_depth": 100,
                "use_initial_guess": True,
                "use_sim_time": True,
            },
        ],
        # Hot reload: register_node listens to the trainer's checkpoints.
        remappings=remaps + [("~/checkpoint", "/trainer_node/checkpoint")],
    )
    trainer = Node(
        package="direg_ros",
        executable="trainer_node",
        name="trainer_node",
        output="screen",
        condition=IfCondition(arg("train")),
        parameters=[
            os.path.join(share, "config", "trainer_node.yaml"),
            {
                "mode": "live",
                "out_dir": arg("out_dir"),
                "qos_reliability": "reliable",
                "use_sim_time": True,
            },
        ],
        remappings=remaps,
    )
    direg_play = ExecuteProcess(
        cmd=[
            "direg",
            "play",
            arg("bag"),
            "--clock",
            "--rate",
            arg("rate"),
            "--wait-for",
            arg("points_topic"),
        ],
        output="screen",
        condition=LaunchConfigurationEquals("player", "direg"),
    )
    ros2_play = ExecuteProcess(
        cmd=["ros2", "bag", "play", arg("bag"), "--clock", "--rate", arg("rate")],
        output="screen",
        condition=LaunchConfigurationEquals("player", "ros2"),
    )
    return LaunchDescription(args + [register, trainer, direg_play, ros2_play])
