"""The generic controller node: any :class:`~controller_nodes.base.Controller` on the ROS 2 graph.

Subscribes ``state`` (sensor_msgs/JointState), answers every state message with one command:
the tail torque on ``<output>/tail_torque`` (tailed vehicle) and then the thrust on
``<output>/thrust``, tagged with the stamp of the state it answers (the lockstep protocol of
:mod:`sim_node.node`). ``output`` defaults to ``cmd`` (straight to the simulator); under the
command mux each controller gets its own, e.g. ``controllers/pd/cmd``.

Parameters (one mapping, :func:`config_from_parameters`): ``controller`` (``pd`` | ``policy``),
``gains_file`` (PD gains YAML, "" = the shipped gains), ``policy_file`` (``.npz``/``.json`` or a
shipped policy's name), ``tail``, ``vehicle_json``, ``dt``, ``goal`` ([g_x, g_y]: the controller
sees the error state, thesis ch. 3.1), ``output`` (a relative topic prefix, refused at start-up
if rclpy would refuse ``<output>/thrust``), ``realtime_priority`` (0: normal scheduling; 1..99:
SCHED_FIFO for every thread, :func:`birotor.ros_util.realtime_scheduling`),
``wait_for_subscribers`` (default 1: the
state is subscribed only once each command topic has that many readers, matched from this
writer's side, so that the sim, which waits for its state subscribers, never starts before the
answers can reach a reader; 0 = at once). It runs on sim time (``use_sim_time``); its
law needs no clock: it is the state's stamp that dates an answer. With ``use_sim_time`` the
node's ROS clock is set from each state's stamp (the sim publishes ``/clock`` with that same
stamp right after the state) instead of by a ``/clock`` subscription: one message and one
process wake-up less per step on the lockstep loop. A state stamped 0 starts a
run: the controller is ``reset()`` (a policy's rotor-speed estimate starts from hover again).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any

from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from birotor.ros_util import (
    DEFAULT_NAMESPACE,
    RELIABLE,
    LeanExecutor,
    SimClock,
    Stop,
    as_float,
    as_floats,
    as_int,
    as_str,
    check_topic,
    node_main,
    param,
    realtime_scheduling,
    short_of_readers,
    vehicle_from_parameters,
    wait_while_missing,
)
from controller_nodes import base
from controller_nodes.answering import Answerer, BadState, UnusableCommand
from controller_nodes.base import CONTROLLER_KINDS, Controller
from sim_node.params import SimConfig, VehicleParams
from sim_node.protocol import check_output_prefix, check_realtime_priority, check_subscriber_count


@dataclass(frozen=True)
class ControllerNodeConfig:
    """What the controller node is told. ``gains_file``/``policy_file``: "" = none."""

    vehicle: VehicleParams = field(default_factory=VehicleParams.no_tail)
    controller: str = "pd"
    gains_file: str = ""
    policy_file: str = ""
    goal: tuple[float, float] = (0.0, 0.0)
    output: str = "cmd"
    sim: SimConfig = field(default_factory=SimConfig)
    realtime_priority: int = 0  # SCHED_FIFO priority of every thread (0: normal; birotor.ros_util)
    wait_for_subscribers: int = 1  # command readers each output must have matched before state is subscribed

    def __post_init__(self) -> None:
        check_realtime_priority(self.realtime_priority)
        check_subscriber_count(self.wait_for_subscribers)
        if self.controller not in CONTROLLER_KINDS:
            raise ValueError(f"controller must be one of {CONTROLLER_KINDS}, got {self.controller!r}")
        if self.controller == "policy" and not self.policy_file:
            raise ValueError("controller 'policy' needs the parameter policy_file")
        if self.controller == "pd" and self.policy_file:
            raise ValueError("policy_file applies to controller 'policy'")
        if self.controller == "policy" and self.gains_file:
            raise ValueError("gains_file applies to controller 'pd'")
        if len(self.goal) != 2 or not all(math.isfinite(v) for v in self.goal):
            raise ValueError(f"goal must be 2 finite values [g_x, g_y], got {list(self.goal)}")
        check_output_prefix(self.output)


def config_from_parameters(node: Node) -> ControllerNodeConfig:
    """The one mapping of the controller node's ROS parameters onto :class:`ControllerNodeConfig`."""
    d = ControllerNodeConfig()
    cfg = ControllerNodeConfig(
        vehicle=vehicle_from_parameters(node),
        controller=param(node, "controller", d.controller, as_str, "the control law: pd | policy"),
        gains_file=param(node, "gains_file", d.gains_file, as_str,
                         "PD gains YAML (birotor tune-pd writes one); \"\" = the shipped gains"),
        policy_file=param(node, "policy_file", d.policy_file, as_str,
                          "policy .npz (or its .json), or a shipped policy's name; required with controller policy"),
        goal=param(node, "goal", list(d.goal), as_floats,  # type: ignore[arg-type]  # __post_init__ checks its length
                   "[g_x, g_y] in m, the goal position"),
        output=param(node, "output", d.output, as_str,
                     "relative topic prefix of the commands: <output>/thrust, <output>/tail_torque"),
        sim=SimConfig(dt=param(node, "dt", d.sim.dt, as_float,
                               "s, the control step (the policy's rotor-speed estimate; PD ignores it)")),
        realtime_priority=param(node, "realtime_priority", d.realtime_priority, as_int,
                                "1..99: SCHED_FIFO for every thread (needs CAP_SYS_NICE); 0 = normal"),
        wait_for_subscribers=param(node, "wait_for_subscribers", d.wait_for_subscribers, as_int,
                                   "readers (the mux) each command topic must match before the state is subscribed"),
    )
    check_topic(node, "output", cfg.output, suffix="thrust")  # (and tail_torque: the same prefix)
    return cfg


def build_controller(cfg: ControllerNodeConfig) -> Controller:
    """The control law the configuration names (:func:`controller_nodes.base.build_controller`); a bad
    gains or policy file is a ValueError."""
    return base.build_controller(cfg.controller, cfg.vehicle, cfg.sim, cfg.gains_file, cfg.policy_file)


class ControllerNode(Node):
    def __init__(self) -> None:
        super().__init__("controller", namespace=DEFAULT_NAMESPACE)
        self.cfg = config_from_parameters(self)
        self.vehicle = self.cfg.vehicle
        self.controller = build_controller(self.cfg)
        out = self.cfg.output
        self.pub_tail = (
            self.create_publisher(Float64, f"{out}/tail_torque", RELIABLE) if self.vehicle.tail else None
        )
        self.pub_thrust = self.create_publisher(Float64MultiArray, f"{out}/thrust", RELIABLE)
        self.sub_state: Any = None  # subscribed in run(), once the answers have a reader
        self.answerer = Answerer(self.vehicle, self.controller, self.cfg.goal)
        self._sim_clock = SimClock(self)  # use_sim_time: the clock follows the states
        self.executor_ = LeanExecutor(self)
        self.answers = 0
        self.bad_states = 0
        self.get_logger().info(
            f"{self.cfg.controller} controller ({'tail' if self.vehicle.tail else 'no tail'}) -> "
            f"{self.pub_thrust.topic_name}"
        )

    def _on_state(self, data: bytes) -> None:
        if self.answerer.repeat(data, time.monotonic()):
            return
        try:
            t, tail, thrust = self.answerer.answer(data)
        except BadState as exc:
            self.bad_states += 1
            at = "" if exc.t_ns is None else f" at t={exc.t_ns} ns"
            text = str(exc) if isinstance(exc, UnusableCommand) else f"ignoring state{at}: {exc}"
            self.get_logger().error(text, throttle_duration_sec=1.0)
            return
        if tail is not None and self.pub_tail is not None:
            self.pub_tail.publish(tail)  # before the thrust: the lockstep protocol
        self.pub_thrust.publish(thrust)
        self.answers += 1
        self._sim_clock.set(t)  # after the answer is out: off the loop's critical path

    def run(self) -> int:
        self._wait_for_readers()
        self.sub_state = self.create_subscription(JointState, "state", self._on_state, RELIABLE, raw=True)
        realtime_scheduling(self, self.cfg.realtime_priority)
        spin = self.executor_.spin_once
        while not Stop.requested:
            spin(0.1)
        return 0

    def _wait_for_readers(self) -> None:
        """Subscribe to the state only once each command writer has matched ``wait_for_subscribers``
        readers (the mux's or the sim's), seen from the writer's side: a sample reaches only the
        readers its writer has matched, and the sim starts when it has matched the state readers
        it waits for. So the first answer has somewhere to go (it was once lost, and under load a
        backup controller's answers reached the mux only 2 s into a flight)."""
        need = self.cfg.wait_for_subscribers
        pubs = [p for p in (self.pub_tail, self.pub_thrust) if p is not None]
        wait_while_missing(self, self.executor_, lambda: short_of_readers(pubs, need),
                           f"{need} subscriber(s) before subscribing to state")

    def close(self) -> None:
        pass

    def describe(self) -> dict[str, Any]:
        return self.controller.describe()


def main(args: list[str] | None = None) -> int:
    """Entry point of the controller node (``birotor node controller``, ros_pkgs' executable)."""
    return node_main(ControllerNode, args, "controller node")


if __name__ == "__main__":
    sys.exit(main())
