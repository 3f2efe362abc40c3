"""Services whose callbacks may block, on their own executor thread.

rclpy's ``MultiThreadedExecutor`` busy-polls whenever a callback is ready but not yet started on
its pool, so a node streaming 13 Hz scans burns most of a core in its wait loop (register_node
and trainer_node both measured so: docs/ROS.md). The nodes therefore spin a
``SingleThreadedExecutor``, which must never block. A service that waits for something slow
(trainer_node's ``~/save_now`` waits for the training step to end and the checkpoint to be
written) lives instead on a companion node, ``<node>_services``, spun by its own single-threaded
executor on a daemon thread. Its services keep the owner's names (``/trainer_node/save_now``), so
callers see no difference; a blocked call stalls only the other services of the companion.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from rclpy.node import Node


class ServiceThread:
    """A companion of ``owner`` that serves ``<owner's full name>/<name>`` services on its own
    thread. ``close()`` before the owner is destroyed."""

    def __init__(self, owner: Node) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        # No global arguments: a ``-r __node:=NAME`` remap meant for the owner must not rename the
        # companion to the same name. The owner's full name, remaps applied, prefixes the services.
        self.node = rclpy.create_node(
            f"{owner.get_name()}_services",
            namespace=owner.get_namespace(),
            context=owner.context,
            use_global_arguments=False,
            start_parameter_services=False,
        )
        self._prefix = owner.get_fully_qualified_name().rstrip("/")
        self._closing = False
        self._executor = SingleThreadedExecutor(context=owner.context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(
            target=self._spin, name=f"{owner.get_name()}_services", daemon=True
        )
        self._thread.start()

    def create_service(self, srv_type: Any, name: str, callback: Callable[..., Any]) -> Any:
        """``srv_type`` served as ``<owner>/<name>`` (``name`` without the ``~/``)."""
        return self.node.create_service(srv_type, f"{self._prefix}/{name}", callback)

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            self._executor.spin()
        except ExternalShutdownException:  # the context was shut down: a normal end
            pass
        except Exception:
            # Ctrl-C shuts the context down from the signal handler; if that lands while the
            # executor builds its wait set, rclpy raises from there (RCLError, RuntimeError)
            # instead of ExternalShutdownException. Also a normal end; any other error is not.
            if self.node.context.ok() and not self._closing:
                raise

    def close(self, timeout: float = 5.0) -> None:
        """Stop the thread (a callback still blocked is left to end on its own: the thread is a
        daemon) and destroy the companion node."""
        self._closing = True
        self._executor.shutdown(timeout_sec=timeout)
        self._thread.join(timeout=timeout)
        if not self._thread.is_alive():
            self.node.destroy_node()
