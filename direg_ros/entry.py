"""The one way both nodes start: ``--help`` without ROS, else rclpy spinning an executor until
shutdown (Ctrl-C and external shutdown are normal ends)."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any

from direg_ros.params import help_text


def spin_node(
    factory: Callable[[str], Any], node_name: str, args: Sequence[str] | None = None
) -> int:
    """Start rclpy, spin ``factory(node_name)`` on a ``SingleThreadedExecutor`` until shutdown.
    One thread: rclpy's ``MultiThreadedExecutor`` busy-polls while its callbacks wait for a pool
    thread and took most of a core under a 13 Hz stream (docs/ROS.md). A service that must block
    goes on its own thread (``direg_ros.service_thread``)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    rclpy.init(args=args)
    node = None
    try:
        node = factory(node_name)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


def node_main(
    argv: Sequence[str] | None,
    params_cls: type,
    node_name: str,
    summary: str,
    run: Callable[[list[str]], int],
) -> int:
    """``--help`` / ``-h`` before ``--ros-args`` prints the parameters; anything else runs the
    node."""
    args = list(sys.argv[1:] if argv is None else argv)
    user_args = args[: args.index("--ros-args")] if "--ros-args" in args else args
    if "-h" in user_args or "--help" in user_args:
        print(help_text(params_cls, node_name, summary))
        return 0
    return run([node_name, *args])
