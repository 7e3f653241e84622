"""Helpers shared by the tests that fly real graphs (imported by the test modules, not a test)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from birotor.commands import fly as fly_cmd


def fly_args(**overrides: object) -> argparse.Namespace:
    """``birotor fly``'s parsed defaults with ``overrides`` set."""
    parser = argparse.ArgumentParser()
    fly_cmd.configure(parser)
    args = parser.parse_args([])
    for key, value in overrides.items():
        setattr(args, key, value)
    return args


def processes_mentioning(path: Path) -> list[int]:
    """PIDs whose command line names ``path`` (a graph's log folder: its nodes' parameter files live there)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if str(path).encode() in (entry / "cmdline").read_bytes():
                    found.append(int(entry.name))
            except OSError:
                pass
    return found


def close_probe(rclpy: Any, executor: Any, nodes: list[Any], contexts: list[Any], quiet: float = 0.5,
                limit: float = 5.0) -> None:
    """Destroy a test's in-process probe nodes and their contexts once the ROS graph they see has
    been still for ``quiet`` seconds (waiting at most ``limit``).

    Why: Fast DDS 2.14 can livelock when it destroys a participant while one of that participant's
    discovery callbacks is in flight: ``DomainParticipant::set_listener(nullptr)`` (rmw's
    ``destroy_participant``) spins, holding the participant's mutex, for the callback to end, and
    the callback waits for that mutex. Seen once here (2026-12-17): a probe closed just as the sim
    exited, and the pytest process spun in ``rmw_destroy_node`` for over ten minutes, holding the
    GIL (so no Python timeout could fire). Compare eProsima/Fast-DDS#6513. Letting the departures
    of the nodes that are ending be processed first closes that window.
    """
    node = nodes[0]
    last: object = None
    since = time.monotonic()
    deadline = since + limit
    while time.monotonic() < deadline:
        snapshot = (sorted(node.get_node_names_and_namespaces()),
                    sorted((name, tuple(types)) for name, types in node.get_topic_names_and_types()))
        now = time.monotonic()
        if snapshot != last:
            last, since = snapshot, now
        elif now - since >= quiet:
            break
        time.sleep(0.05)
    executor.shutdown()
    for n in nodes:
        n.destroy_node()
    for context in contexts:
        rclpy.try_shutdown(context=context)

