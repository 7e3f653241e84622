"""The nodes' executor (:class:`birotor.ros_util.LeanExecutor`): a subscription marked slow is
served on the service cadence (or with ``everything=True``), not at every spin of the loop.

A real rclpy node in this process, on its own context and a free ROS_DOMAIN_ID (this host only,
conftest);
the cadence is set to an hour so that nothing depends on wall time."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from birotor import ros_util
from birotor.graph import free_domain_id

pytestmark = [pytest.mark.ros, pytest.mark.timeout(60)]


@pytest.fixture
def node() -> Iterator[Any]:
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context, domain_id=free_domain_id())
    n = rclpy.create_node("lean_executor_probe", context=context)
    try:
        yield n
    finally:
        n.destroy_node()
        rclpy.try_shutdown(context=context)


def test_a_slow_subscription_waits_for_the_cadence_or_everything(node: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    from std_msgs.msg import String

    monkeypatch.setattr(ros_util, "SERVICE_POLL_S", 3600.0)
    got: dict[str, list[str]] = {"fast": [], "slow": []}
    pubs = {k: node.create_publisher(String, f"probe/{k}", ros_util.RELIABLE) for k in got}
    subs = {k: node.create_subscription(String, f"probe/{k}", lambda m, k=k: got[k].append(m.data),
                                        ros_util.RELIABLE) for k in got}
    ex = ros_util.LeanExecutor(node)
    ex.serve_slowly(subs["slow"])
    for _ in range(200):
        if all(p.get_subscription_count() >= 1 for p in pubs.values()):
            break
        ex.spin_once(0.02)
    assert all(p.get_subscription_count() >= 1 for p in pubs.values())
    ex.spin_once(0.0, everything=True)  # the next cadence poll is an hour away from here
    pubs["slow"].publish(String(data="s"))
    pubs["fast"].publish(String(data="f"))
    for _ in range(100):
        if got["fast"]:
            break
        ex.spin_once(0.05)
    for _ in range(5):
        ex.spin_once(0.02)
    assert got == {"fast": ["f"], "slow": []}  # served at every spin / not before its cadence
    for _ in range(100):  # (the slow message is there by now: the fast one, sent after it, came)
        if got["slow"]:
            break
        ex.spin_once(0.05, everything=True)
    assert got == {"fast": ["f"], "slow": ["s"]}
