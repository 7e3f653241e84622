"""Write an in-process :class:`~controller_nodes.runner.Trajectory` as a run file.

Same topics, types and bytes as the ROS graph records, so ``birotor eval`` cannot tell the two
apart: the messages are packed by the simulator node's own packers (:class:`sim_node.lockstep.StepMessages`,
:mod:`sim_node.cdr`; tested to decode exactly as rclpy's serialization of the
:mod:`sim_node.ros_messages` builders does), which cost a fraction of building rclpy messages and
serializing them (``birotor cases 2`` spent most of its flying time there). No rclpy.

Timing: step k is at ``t_k = k * dt_ns`` (integer nanoseconds, no float drift). At every
``t_k`` the simulator's messages (clock, state with the generalized forces of the step that
ended there, actual rotor thrust, odometry); then the command the controller computed from
state k, logged at ``t_k`` and tagged with it (``answers_ns=<t_k>`` in its layout label, as the
graph's controllers tag their answers, :mod:`sim_node.lockstep`), which acts on the step
``t_k -> t_{k+1}`` (Trajectory row k+1). The last state has no command after it (a recorded
graph run also holds the controller's answer to it, which nothing flies). Tested byte for byte
against a lockstep ``birotor fly`` of the same controller and start (tests/test_determinism.py),
``/diagnostics`` aside (wall-time figures).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from runlog.writer import GRAPH_WRITER_QOS, RunWriter
from sim_node import cdr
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

    ``dt`` defaults to the spacing of ``traj.times`` (the sim config's control step). A trajectory with
    a non-finite or misshapen row is refused (``ValueError``) before the file is created.
    """
    from sim_node.lockstep import StepMessages

    vehicle = traj.vehicle
    _check_rows(traj)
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
        msgs, write, tail = StepMessages(vehicle), writer.write, vehicle.tail
        commands = traj.commands.tolist()
        for k in range(n):
            t = k * step_ns
            x = traj.states[k]
            write(rm.CLOCK_TOPIC, msgs.clock(t), t)
            write(t_state, msgs.state(t, x, traj.forces[k]), t)
            write(t_thrust, msgs.rotor_thrust(traj.rotor_thrust[k], t), t)
            write(t_odom, msgs.odom(t, x), t)
            if k + 1 < n:
                command = commands[k + 1]
                write(t_cmd, cdr.float64_array2(command[0], command[1], t), t)  # tagged as the graph's answers
                if tail:
                    write(t_tail, cdr.float64(command[2]), t)
        count = writer.messages_written
    seconds = time.perf_counter() - started
    return WriteStats(path=path, messages=count, bytes=path.stat().st_size, seconds=seconds)


def _check_rows(traj: Trajectory) -> None:
    """What the message builders of :mod:`sim_node.ros_messages` check, for the whole trajectory at once:
    every row of the right length and finite (a packed message would carry a NaN where rclpy's
    builders refuse it)."""
    v = traj.vehicle
    n = len(traj.times)
    n_q = len(v.coordinate_names)
    for what, values, width in (("state", traj.states, v.state_dim), ("generalized forces", traj.forces, n_q),
                                ("rotor thrust", traj.rotor_thrust, 2), ("command", traj.commands, v.command_dim)):
        a = np.asarray(values, dtype=float)
        if a.shape != (n, width):
            raise ValueError(f"trajectory {what} must be {n} rows of {width} values, got shape {a.shape}")
        bad = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
        if what == "command":
            bad = bad[bad > 0]  # (row 0, the initial zero command, is not written)
        if bad.size:
            raise ValueError(f"trajectory {what} at step {int(bad[0])} has a non-finite value: {a[bad[0]].tolist()}")
