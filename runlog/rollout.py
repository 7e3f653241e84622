"""Write an in-process :class:`~controller_nodes.runner.Trajectory` as a run file.

Same topics, types and message builders (:mod:`sim_node.ros_messages`) as the ROS graph
records, so ``birotor eval`` cannot tell the two apart. Messages are serialized with
``rclpy.serialization.serialize_message`` (the same FastCDR code the graph uses); ``rclpy`` is
imported here, lazily, and nowhere else in :mod:`runlog`.

Timing: step k is at ``t_k = k * dt_ns`` (integer nanoseconds, no float drift). At every
``t_k`` the simulator's messages (clock, state with the generalized forces of the step that
ended there, actual rotor thrust, odometry); then the command the controller computed from
state k, logged at ``t_k``, which acts on the step ``t_k -> t_{k+1}`` (Trajectory row k+1).
The last state has no command after it.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from runlog.writer import GRAPH_WRITER_QOS, RunWriter
from sim_node import ros_messages as rm

if TYPE_CHECKING:
    from controller_nodes.runner import Trajectory


@dataclass(frozen=True)
class WriteStats:
    path: Path
    messages: int
    bytes: int
    seconds: float  # wall time spent serializing and writing

    @property
    def messages_per_second(self) -> float:
        return self.messages / self.seconds if self.seconds > 0 else float("inf")


def dt_ns(dt: float) -> int:
    """Control step in integer nanoseconds; ``ValueError`` unless dt is a whole number of ns."""
    ns = round(dt * 1e9)
    if ns <= 0 or abs(ns - dt * 1e9) > 1e-3:
        raise ValueError(f"dt must be a positive whole number of nanoseconds, got {dt!r} s")
    return int(ns)


def write_trajectory(
    path: str | Path,
    traj: Trajectory,
    metadata: Mapping[str, Any],
    dt: float | None = None,
    namespace: str = rm.NAMESPACE,
    compression: str = "zstd",
) -> WriteStats:
    """Serialize every step of ``traj`` into the run file ``path``; returns size and speed figures.

    ``dt`` defaults to the spacing of ``traj.times`` (the sim config's control step).
    """
    from rclpy.serialization import serialize_message  # the one rclpy import of runlog

    vehicle = traj.vehicle
    if dt is None:
        sim = metadata.get("sim_config")
        dt = float(sim["dt"]) if isinstance(sim, dict) and "dt" in sim else float(traj.times[1] - traj.times[0])
    step_ns = dt_ns(dt)
    topics = rm.topics_for(vehicle, namespace)
    t_state = rm.topic_name("state", namespace)
    t_thrust = rm.topic_name("rotor_thrust", namespace)
    t_odom = rm.topic_name("odom", namespace)
    t_cmd = rm.topic_name("cmd/thrust", namespace)
    t_tail = rm.topic_name("cmd/tail_torque", namespace)
    n = len(traj.times)
    started = time.perf_counter()
    path = Path(path)
    with RunWriter(path, metadata, compression=compression) as writer:
        for topic, msgtype in topics.items():
            writer.add_channel(topic, msgtype, [GRAPH_WRITER_QOS])  # as the sim node and the mux offer them
        for k in range(n):
            t = k * step_ns
            writer.write(rm.CLOCK_TOPIC, serialize_message(rm.clock_msg(t)), t)
            writer.write(t_state, serialize_message(rm.state_msg(vehicle, t, traj.states[k], traj.forces[k])), t)
            writer.write(t_thrust, serialize_message(rm.rotor_thrust_msg(traj.rotor_thrust[k], t)), t)
            writer.write(t_odom, serialize_message(rm.odom_msg(vehicle, t, traj.states[k])), t)
            if k + 1 < n:
                command = traj.commands[k + 1]
                writer.write(t_cmd, serialize_message(rm.thrust_cmd_msg(command)), t)
                if vehicle.tail:
                    writer.write(t_tail, serialize_message(rm.tail_cmd_msg(command[2])), t)
        count = writer.messages_written
    seconds = time.perf_counter() - started
    return WriteStats(path=path, messages=count, bytes=path.stat().st_size, seconds=seconds)
