"""ServiceThread: a node's blocking services served on their own thread, under the node's name
(remaps included), while the node's own executor is free (here: not even spinning)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Any

import pytest
from ros_support import DOMAIN_ID, RosHarness, ros, wait_until  # noqa: F401

pytestmark = pytest.mark.ros


@pytest.fixture
def owner() -> Iterator[Any]:
    """A node named ``renamed`` by a ``__node`` remap (as ``ros2 run ... -r __node:=renamed``),
    in its own context, never spun."""
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID, args=["--ros-args", "-r", "__node:=renamed"])
    node = rclpy.create_node("trainer_node", context=ctx)
    yield node
    node.destroy_node()
    rclpy.shutdown(context=ctx)


def test_services_answer_under_the_owners_name_and_block_only_themselves(
    ros: RosHarness, owner: Any
) -> None:
    from std_srvs.srv import Trigger

    from direg_ros.service_thread import ServiceThread

    assert owner.get_name() == "renamed"
    release, entered = threading.Event(), threading.Event()

    def slow(request: Any, response: Any) -> Any:
        entered.set()
        release.wait(30)
        response.success, response.message = True, threading.current_thread().name
        return response

    services = ServiceThread(owner)
    try:
        services.create_service(Trigger, "save_now", slow)
        assert services.node.get_name() == "renamed_services"  # not renamed to the owner's name
        client = ros.client(Trigger, "/renamed/save_now")
        future = client.call_async(Trigger.Request())
        wait_until(entered.is_set, 20, "the service callback running")
        assert not future.done()  # the reply waits for the callback ...
        release.set()
        wait_until(future.done, 20, "the reply")
        reply = future.result()
        # ... which ran on the companion's thread: the owner was never spun
        assert reply.success and reply.message == "renamed_services", reply.message
    finally:
        release.set()
        services.close()
    assert not services._thread.is_alive()


def test_a_context_shut_down_while_the_wait_set_is_built_ends_the_thread_quietly() -> None:
    """Ctrl-C shuts the context down from the signal handler; landing while the executor builds
    its wait set, rclpy raises from there (not ExternalShutdownException): a normal end then,
    while the same error with the context up still surfaces."""
    from types import SimpleNamespace

    import rclpy

    from direg_ros.service_thread import ServiceThread

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    node = rclpy.create_node("trainer_node", context=ctx)
    services = ServiceThread(node)
    services.close()
    services._closing = False  # as before a Ctrl-C: the thread was never asked to stop

    def spin() -> None:
        raise RuntimeError("Cannot enter context if context is None")

    services._executor = SimpleNamespace(spin=spin)  # type: ignore[assignment]
    try:
        with pytest.raises(RuntimeError, match="context is None"):
            services._spin()  # the context is up: a real error
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    services._spin()  # the context is down: quiet
