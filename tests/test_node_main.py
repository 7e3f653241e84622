"""The nodes' common process main (``birotor.ros_util.node_main``): a teardown that hangs in the
middleware does not leave the process behind.

Each case runs a real rclpy node in a fresh interpreter on its own free ROS_DOMAIN_ID (this host
only). The node's ``destroy_node`` sleeps to stand in for the DDS participant's destruction that
once did not return (an installed ``cmd_mux``, 2026-12-17)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from birotor.graph import free_domain_id, graph_env

pytestmark = [pytest.mark.ros, pytest.mark.timeout(120)]

SCRIPT = textwrap.dedent("""
    import sys, time
    from rclpy.node import Node
    from birotor import ros_util

    ros_util.TEARDOWN_LIMIT_S = {limit}

    class Hangs(Node):
        def __init__(self):
            super().__init__("teardown_probe")

        def run(self):
            return {code}

        def close(self):
            print("closed", flush=True)

        def destroy_node(self):
            time.sleep({hang})
            super().destroy_node()

    sys.exit(ros_util.node_main(Hangs, [], "probe node"))
""")


def _run(code: int, hang: float, limit: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", SCRIPT.format(code=code, hang=hang, limit=limit)], capture_output=True,
                          text=True, timeout=90, env=graph_env(free_domain_id()))


def test_a_hung_teardown_ends_the_process_with_the_runs_code_and_its_stacks() -> None:
    proc = _run(code=3, hang=600, limit=1.0)
    assert proc.returncode == 3, (proc.returncode, proc.stderr[-2000:])
    assert "closed" in proc.stdout  # the node's own ending ran before the watchdog was armed
    assert "probe node: the middleware's teardown did not end within 1 s" in proc.stderr, proc.stderr[-2000:]
    assert "destroy_node" in proc.stderr  # the stack shows where it waited


def test_a_normal_teardown_is_not_cut_short() -> None:
    proc = _run(code=0, hang=0.2, limit=3.0)  # the production limit (ros_util.TEARDOWN_LIMIT_S)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "teardown did not end" not in proc.stderr
