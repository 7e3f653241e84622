"""The simulator node: :class:`sim_node.world.World` on the ROS 2 graph, plus the graph's shared plumbing.

Topics (INTERFACES.md; names relative to the node namespace, default ``/birotor``):
publishes ``/clock``, ``state``, ``rotor_thrust``, ``odom`` once per step and ``/diagnostics``
(diagnostic_msgs/DiagnosticArray, every ``diagnostics_period`` of sim time, at once after a
rejected or clamped command, and at the end of a run); subscribes ``cmd/thrust`` and, with
tail, ``cmd/tail_torque``; serves ``reset`` (std_srvs/Trigger: back to the start state).

Modes
-----
``lockstep`` (experiments): publish state k, wait for the command that answers it, step.
Deterministic and as fast as the loop allows. A controller that does not answer within
``lockstep_timeout`` (wall seconds) gets a zero-order hold of the last command and the step is
counted as a *late step*. ``realtime``: a wall-clock loop at 1/dt stepping with the latest
command (zero-order hold; by tag, so an answer overtaken by a newer one is stale), optionally
SCHED_FIFO (``realtime_priority``); it reports period jitter, missed steps (a tick more than one
period late) and the command latency (state published -> its answer received). In both, a
command older than ``command_timeout`` (sim seconds) cuts the motors (ESC signal loss: zero
thrust, zero tail torque), counted per step.

Which command answers state k (lockstep protocol)
-------------------------------------------------
Float64MultiArray has no header, so the answer carries the stamp of the state it answers in
its layout: ``layout.dim[0]`` is the array's one dimension (size 2, stride 2) and its
``label`` reads ``answers_ns=<state header.stamp in ns>`` (:func:`tag_thrust`,
:func:`thrust_tag`). The sim steps when the thrust tagged with the current state's stamp
arrives; a reply with an older tag (a late one, or a second one after a mux swap) is *stale*:
counted and ignored, so a late reply can never shift the pairing. A thrust without a tag
(a third-party controller) answers whatever state is current when it arrives. The tag is
also what the recorder logs a command at (the answered state's time, as ``birotor rollout``)
and how the mux makes a swap lose no step.
``cmd/tail_torque`` (std_msgs/Float64) has no room for a tag: controllers and the mux publish
the tail torque *before* the thrust, and the sim applies the latest tail torque it has when
the tagged thrust arrives. Writers of one participant reach a reader of another in the order
they were sent, and :class:`LeanExecutor` serves ready subscriptions in creation order (the
tail subscription is created first), so the pair stays together.

Command checks: a non-finite or wrong-length command is rejected (it never reaches the world;
in lockstep a rejected *answer* still ends the wait, with the held command), a finite
out-of-range one is clamped to [0, f_max] / [-tau_max, tau_max]; both are counted and reported.

All parameters map onto :class:`SimNodeConfig` in one function, :func:`config_from_parameters`
(YAML in ``ros__parameters`` layout through ``--ros-args --params-file``).

Shared plumbing (used by every node of the graph): :data:`RELIABLE` QoS, the tag helpers,
:class:`LeanExecutor` (a single-threaded executor without rclpy's per-wake task machinery:
about 4x the message rate of ``SingleThreadedExecutor``), parameter helpers and
:func:`node_main` (init, own SIGINT/SIGTERM handling, clean shutdown).
"""

from __future__ import annotations

import gc
import json
import math
import os
import signal
import struct
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from itertools import islice
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension
from std_srvs.srv import Trigger

from controller_nodes.base import error_state
from sim_node import ros_messages as rm
from sim_node.params import SimConfig, VehicleParams
from sim_node.task import out_of_box
from sim_node.world import World

# --- QoS ------------------------------------------------------------------------------------
# Reliable, volatile, depth 10: a control loop has one or two messages in flight.
RELIABLE = QoSProfile(
    depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
)
# The recorder's subscriptions: seconds of messages of slack for a reader on a busy machine
# (keep-last drops the oldest sample of a full reader queue, whatever the reliability).
RECORDING = QoSProfile(
    depth=2000, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
)
LATCHED = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
)
DIAGNOSTICS_TOPIC = "/diagnostics"
DEFAULT_NAMESPACE = "/" + rm.NAMESPACE

# --- the lockstep tag -----------------------------------------------------------------------
ANSWER_KEY = "answers_ns="


def tag_thrust(msg: Float64MultiArray, stamp_ns: int) -> Float64MultiArray:
    """Mark a thrust command as the answer to the state stamped ``stamp_ns`` (see the module doc)."""
    msg.layout.dim = [MultiArrayDimension(label=f"{ANSWER_KEY}{int(stamp_ns)}", size=2, stride=2)]
    return msg


def thrust_tag(msg: Any) -> int | None:
    """The state stamp (ns) a thrust command answers, or ``None`` for an untagged command."""
    dims = msg.layout.dim
    if not dims:
        return None
    label = dims[0].label
    if not label.startswith(ANSWER_KEY):
        return None
    try:
        return int(label[len(ANSWER_KEY):])
    except ValueError:
        return None


def thrust_tag_raw(data: bytes) -> int | None:
    """:func:`thrust_tag` of a *serialized* Float64MultiArray (CDR: encapsulation, then
    ``layout.dim``'s count and its first ``label`` as length + characters + NUL)."""
    if len(data) < 12:
        return None
    order = "<" if data[1] & 1 else ">"
    (count,) = struct.unpack_from(f"{order}I", data, 4)
    if count == 0:
        return None
    (length,) = struct.unpack_from(f"{order}I", data, 8)
    label = data[12:12 + max(length - 1, 0)]
    if not label.startswith(ANSWER_KEY.encode()):
        return None
    try:
        return int(label[len(ANSWER_KEY):])
    except ValueError:
        return None


def stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


# --- executor -------------------------------------------------------------------------------
class LeanExecutor:
    """Serve one node's subscriptions, services and timers from one thread, with little overhead.

    ``spin_once(timeout)`` waits once and then serves *every* ready entity (subscriptions in
    creation order, one message each), calling callbacks directly. rclpy's
    ``SingleThreadedExecutor`` builds a task, a timeout timer and a fresh wait set per
    callback: about 480 us per ping-pong round trip here against 130 us with this one.
    Callback groups, coroutines, guard conditions and QoS-event waitables are not served
    (none of the graph's nodes uses them). Relies on rclpy's pybind11 ``WaitSet`` (pinned
    rclpy, constraints.txt).
    """

    def __init__(self, node: Node) -> None:
        self.node = node
        self._key: tuple[int, int, int] | None = None
        self._subs: list[Any] = []
        self._srvs: list[Any] = []
        self._tmrs: list[Any] = []
        self._ws: Any = None

    def _rebuild(self) -> None:
        n = self.node
        self._subs, self._srvs, self._tmrs = list(n._subscriptions), list(n._services), list(n._timers)
        self._ws = _rclpy.WaitSet(len(self._subs), 0, len(self._tmrs), 0, len(self._srvs), 0, n.context.handle)
        self._key = (len(self._subs), len(self._srvs), len(self._tmrs))

    def spin_once(self, timeout_sec: float) -> int:
        """Wait up to ``timeout_sec`` (0: poll) and serve what is ready; returns the number served."""
        n = self.node
        if self._key != (len(n._subscriptions), len(n._services), len(n._timers)):
            self._rebuild()
        if not n.context.ok():
            raise ExternalShutdownException()
        ws = self._ws
        ws.clear_entities()
        for s in self._subs:
            ws.add_subscription(s.handle)
        for t in self._tmrs:
            ws.add_timer(t.handle)
        for s in self._srvs:
            ws.add_service(s.handle)
        ws.wait(max(0, int(timeout_sec * 1e9)))
        served = 0
        ready = ws.get_ready_entities("subscription")
        if ready:
            for s in self._subs:
                if s.handle.pointer in ready:
                    taken = s.handle.take_message(s.msg_type, s.raw)
                    if taken is not None:
                        s.callback(taken[0])
                        served += 1
        if self._tmrs:
            ready_t = ws.get_ready_entities("timer")
            for t in self._tmrs:
                if t.handle.pointer in ready_t and t.handle.is_timer_ready():
                    t.handle.call_timer()
                    t.callback()
                    served += 1
        if self._srvs:
            ready_s = ws.get_ready_entities("service")
            for s in self._srvs:
                if s.handle.pointer in ready_s:
                    request, header = s.handle.service_take_request(s.srv_type.Request)
                    if header is not None:
                        s.send_response(s.callback(request, s.srv_type.Response()), header)
                        served += 1
        return served


# --- parameters -----------------------------------------------------------------------------
def param(node: Node, name: str, default: Any) -> Any:
    """Declare ``name`` (any type: YAML writes 4 for 4.0) and return its value."""
    node.declare_parameter(name, default, ParameterDescriptor(name=name, dynamic_typing=True))
    return node.get_parameter(name).value


def as_float(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"parameter {name} must be a number, got {value!r}")
    return float(value)


def as_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"parameter {name} must be an integer, got {value!r}")
    return int(value)


def as_bool(value: Any, name: str) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"parameter {name} must be true or false, got {value!r}")
    return value


def as_floats(value: Any, name: str) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) and not hasattr(value, "tolist"):
        raise ValueError(f"parameter {name} must be a list of numbers, got {value!r}")
    return tuple(as_float(v, name) for v in list(value))


def vehicle_from_parameters(node: Node) -> VehicleParams:
    """``tail`` (bool) and ``vehicle_json`` (a JSON object of VehicleParams fields; "" = Table 4.2)."""
    tail = as_bool(param(node, "tail", False), "tail")
    text = param(node, "vehicle_json", "")
    if not isinstance(text, str):
        raise ValueError(f"parameter vehicle_json must be a JSON string, got {text!r}")
    if not text.strip():
        return VehicleParams.for_tail(tail)
    try:
        values = json.loads(text)
    except ValueError as exc:
        raise ValueError(f"parameter vehicle_json is not valid JSON: {exc}") from exc
    if not isinstance(values, dict):
        raise ValueError("parameter vehicle_json must be a JSON object of vehicle parameters")
    values.setdefault("tail", tail)
    if bool(values["tail"]) != tail:
        raise ValueError(f"parameter tail={tail} contradicts vehicle_json tail={values['tail']}")
    return VehicleParams.from_dict(values)


# --- process main ---------------------------------------------------------------------------
class Stop:
    """SIGINT/SIGTERM set a flag the nodes' loops poll (their waits are bounded to 0.1 s)."""

    requested = False
    signal_name = ""

    @classmethod
    def install(cls) -> None:
        def handler(signum: int, _frame: object) -> None:
            cls.requested = True
            cls.signal_name = signal.Signals(signum).name

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)


def node_main(build: Callable[[], Any], args: list[str] | None, what: str) -> int:
    """Common ``main``: rclpy.init, build the node (a bad parameter is a one-line error, exit 2),
    ``node.run()`` until done or SIGINT/SIGTERM, then a clean shutdown."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    Stop.install()
    node = None
    code = 0
    try:
        try:
            node = build()
        except (ValueError, OSError) as exc:
            print(f"{what}: error: {exc}", file=sys.stderr, flush=True)
            return 2
        # Everything imported and built so far lives for the whole process: keep it out of the
        # cyclic collector, whose full passes would otherwise stall the loop for milliseconds.
        gc.freeze()
        code = int(node.run() or 0)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            try:
                node.close()
            finally:
                node.destroy_node()
        rclpy.try_shutdown()
    return code


def rss_mb() -> float:
    """Resident memory of this process, MB (Linux /proc)."""
    try:
        with open(f"/proc/{os.getpid()}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def percentile_ms(samples: Any, q: float) -> float:
    return float(np.percentile(np.asarray(samples), q) * 1e3) if len(samples) else float("nan")


# --- the simulator --------------------------------------------------------------------------
MODES = ("lockstep", "realtime")


@dataclass(frozen=True)
class SimNodeConfig:
    """Everything the simulator node is told (ROS parameters, see :func:`config_from_parameters`).

    ``start``: the full state (2 values = p_x, p_y with the rest zero). ``duration`` in sim
    seconds, 0 = forever. ``lockstep_timeout`` wall seconds; ``command_timeout`` and
    ``diagnostics_period`` sim seconds. ``wait_for_subscribers``: state subscribers (controllers
    + recorder) that must be matched, with a command publisher, before the first step (0: start
    at once); ``wait_for_recorder`` also waits for subscribers of rotor_thrust, odom, /clock and
    /diagnostics; ``settle_time`` (wall s) the graph must stay ready before the first step (a reader
    sees its writer a moment before the writer sees the reader: until then nothing reaches it).
    ``realtime_priority`` > 0: run the simulator thread SCHED_FIFO at that priority (needs
    CAP_SYS_NICE; without it a warning and normal scheduling) for a steadier realtime period.
    ``stop_on_exit``: end the run when it leaves the 10 m box (4.20), as
    :func:`controller_nodes.runner.run` does.
    """

    vehicle: VehicleParams = field(default_factory=VehicleParams.no_tail)
    sim: SimConfig = field(default_factory=SimConfig)
    start: tuple[float, ...] = (2.0, 0.0)
    goal: tuple[float, float] = (0.0, 0.0)
    mode: str = "lockstep"
    duration: float = 4.0
    lockstep_timeout: float = 1.0
    command_timeout: float = 0.1
    wait_for_subscribers: int = 1
    wait_for_recorder: bool = False
    settle_time: float = 0.0
    realtime_priority: int = 0
    exit_when_done: bool = False
    stop_on_exit: bool = True
    diagnostics_period: float = 0.1

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if len(self.start) not in (2, self.vehicle.state_dim) or not all(math.isfinite(v) for v in self.start):
            raise ValueError(
                f"start must be 2 finite values [p_x, p_y] or {self.vehicle.state_dim} {self.vehicle.state_names}, "
                f"got {list(self.start)}"
            )
        if len(self.goal) != 2 or not all(math.isfinite(v) for v in self.goal):
            raise ValueError(f"goal must be 2 finite values [g_x, g_y], got {list(self.goal)}")
        for name in ("duration", "lockstep_timeout", "command_timeout", "diagnostics_period"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0 or (v == 0 and name != "duration"):
                raise ValueError(f"{name} must be a {'non-negative' if name == 'duration' else 'positive'} "
                                 f"finite number of seconds, got {v!r}")
        if not (math.isfinite(self.settle_time) and self.settle_time >= 0):
            raise ValueError(f"settle_time must be >= 0 s, got {self.settle_time!r}")
        if not 0 <= self.realtime_priority <= 99:
            raise ValueError(f"realtime_priority must be in 0..99, got {self.realtime_priority}")
        if self.wait_for_subscribers < 0:
            raise ValueError(f"wait_for_subscribers must be >= 0, got {self.wait_for_subscribers}")

    @property
    def start_state(self) -> np.ndarray:
        x = np.zeros(self.vehicle.state_dim)
        x[: len(self.start)] = self.start
        return x

    @property
    def step_ns(self) -> int:
        return round(self.sim.dt * 1e9)

    @property
    def steps(self) -> int | None:
        """Steps of the run, None = forever."""
        return round(self.duration / self.sim.dt) if self.duration > 0 else None


def config_from_parameters(node: Node) -> SimNodeConfig:
    """The one mapping of the sim node's ROS parameters onto :class:`SimNodeConfig`."""
    d = SimNodeConfig()
    vehicle = vehicle_from_parameters(node)
    sim = SimConfig(
        dt=as_float(param(node, "dt", d.sim.dt), "dt"),
        substeps=as_int(param(node, "substeps", d.sim.substeps), "substeps"),
        iterations=as_int(param(node, "iterations", d.sim.iterations), "iterations"),
    )
    mode = param(node, "mode", d.mode)
    return SimNodeConfig(
        vehicle=vehicle,
        sim=sim,
        start=as_floats(param(node, "start", list(d.start)), "start"),
        goal=as_floats(param(node, "goal", list(d.goal)), "goal"),  # type: ignore[arg-type]
        mode=str(mode),
        duration=as_float(param(node, "duration", d.duration), "duration"),
        lockstep_timeout=as_float(param(node, "lockstep_timeout", d.lockstep_timeout), "lockstep_timeout"),
        command_timeout=as_float(param(node, "command_timeout", d.command_timeout), "command_timeout"),
        wait_for_subscribers=as_int(param(node, "wait_for_subscribers", d.wait_for_subscribers),
                                    "wait_for_subscribers"),
        wait_for_recorder=as_bool(param(node, "wait_for_recorder", d.wait_for_recorder), "wait_for_recorder"),
        settle_time=as_float(param(node, "settle_time", d.settle_time), "settle_time"),
        realtime_priority=as_int(param(node, "realtime_priority", d.realtime_priority), "realtime_priority"),
        exit_when_done=as_bool(param(node, "exit_when_done", d.exit_when_done), "exit_when_done"),
        stop_on_exit=as_bool(param(node, "stop_on_exit", d.stop_on_exit), "stop_on_exit"),
        diagnostics_period=as_float(param(node, "diagnostics_period", d.diagnostics_period), "diagnostics_period"),
    )


@dataclass
class SimCounters:
    """What the sim reports on /diagnostics (cumulative over resets, except ``steps``)."""

    steps: int = 0
    late_steps: int = 0
    stale_replies: int = 0
    rejected_commands: int = 0
    clamped_commands: int = 0
    motor_cut_steps: int = 0
    missed_steps: int = 0
    last_problem: str = ""


class SimNode(Node):
    def __init__(self) -> None:
        super().__init__("sim", namespace=DEFAULT_NAMESPACE, start_parameter_services=False)
        self.cfg = config_from_parameters(self)
        self.vehicle = self.cfg.vehicle
        self.world = World(self.vehicle, self.cfg.sim)
        self.count = SimCounters()
        v = self.vehicle
        self._lo = np.array([0.0, 0.0] + ([-v.tail_torque_max] if v.tail else []))
        self._hi = np.array([v.f_max, v.f_max] + ([v.tail_torque_max] if v.tail else []))
        self.pub_clock = self.create_publisher(rm.Clock, rm.CLOCK_TOPIC, RELIABLE)
        self.pub_state = self.create_publisher(rm.JointState, "state", RELIABLE)
        self.pub_thrust = self.create_publisher(Float64MultiArray, "rotor_thrust", RELIABLE)
        self.pub_odom = self.create_publisher(rm.Odometry, "odom", RELIABLE)
        self.pub_diag = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, RELIABLE)
        # Tail first: served before the thrust when both are ready (module doc, lockstep protocol).
        self.sub_tail = (
            self.create_subscription(Float64, "cmd/tail_torque", self._on_tail, RELIABLE) if v.tail else None
        )
        self.sub_thrust = self.create_subscription(Float64MultiArray, "cmd/thrust", self._on_thrust, RELIABLE)
        self.create_service(Trigger, "reset", self._on_reset)
        self.executor_ = LeanExecutor(self)
        # held command (zero-order hold) and when it was accepted (sim ns)
        self.held = np.zeros(v.command_dim)
        self.thrust_time_ns: int | None = None
        self.tail_time_ns: int | None = None
        self.k = 0
        self.awaiting: int | None = None  # lockstep: stamp of the state waiting for its answer
        self._held_tag: int | None = None  # tag of the last accepted answer
        self.answered = False
        self.done = False
        self.terminated = False
        self.problem_this_step = False
        self._next_diag_ns = 0
        self._pub_wall: dict[int, float] = {}
        self.latency: deque[float] = deque(maxlen=100_000)  # the last ~17 min at 100 Hz
        self.jitter: deque[float] = deque(maxlen=100_000)
        self.wall_start: float | None = None
        self.wall_end: float | None = None

    # --- commands ------------------------------------------------------------------------
    def _problem(self, text: str) -> None:
        self.count.last_problem = text
        self.problem_this_step = True

    def _now_ns(self) -> int:
        return self.k * self.cfg.step_ns

    def _on_tail(self, msg: Float64) -> None:
        try:
            tau = rm.tail_from_msg(msg)
        except ValueError as exc:
            self.count.rejected_commands += 1
            self._problem(f"rejected tail torque: {exc}")
            return
        lim = self.vehicle.tail_torque_max
        if not -lim <= tau <= lim:
            self.count.clamped_commands += 1
            self._problem(f"clamped tail torque {tau:g} to +-{lim:g} N m")
            tau = min(max(tau, -lim), lim)
        self.held[2] = tau
        self.tail_time_ns = self._now_ns()

    def _on_thrust(self, msg: Float64MultiArray) -> None:
        tag = thrust_tag(msg)
        lockstep = self.cfg.mode == "lockstep"
        if tag is not None:
            # lockstep: only the answer to the current state; realtime: any answer newer than the held one
            fresh = tag == self.awaiting if lockstep else (self._held_tag is None or tag > self._held_tag)
            if not fresh:
                self.count.stale_replies += 1
                return
            self._held_tag = tag
        if tag is not None and tag in self._pub_wall:
            self.latency.append(time.perf_counter() - self._pub_wall.pop(tag))
        try:
            thrust = rm.thrust_from_msg(msg)
        except ValueError as exc:
            self.count.rejected_commands += 1
            self._problem(f"rejected thrust command: {exc}")
            if lockstep and tag is not None:
                self.answered = True  # the answer came, unusable: hold the last command
            return
        clipped, changed = self._clip(thrust)
        if changed:
            self.count.clamped_commands += 1
            self._problem(f"clamped thrust {thrust.tolist()} to [0, {self.vehicle.f_max:g}] N")
        self.held[:2] = clipped
        self.thrust_time_ns = self._now_ns()
        if lockstep:
            self.answered = True

    def _clip(self, thrust: np.ndarray) -> tuple[np.ndarray, bool]:
        out = np.clip(thrust, self._lo[:2], self._hi[:2])
        return out, bool(np.any(out != thrust))

    def _command(self) -> np.ndarray:
        """The command for this step: the held one, or motors cut if it is too old (ESC signal loss)."""
        now = self._now_ns()
        limit = self.cfg.command_timeout * 1e9
        cmd = self.held.copy()
        cut = False
        if self.thrust_time_ns is None or now - self.thrust_time_ns > limit:
            cmd[:2] = 0.0
            cut = True
        if self.vehicle.tail and (self.tail_time_ns is None or now - self.tail_time_ns > limit):
            cmd[2] = 0.0
            cut = True
        if cut:
            self.count.motor_cut_steps += 1
        return cmd

    # --- publishing ----------------------------------------------------------------------
    def _publish_state(self) -> None:
        t = self._now_ns()
        state = self.world.state
        self._pub_wall[t] = time.perf_counter()
        if len(self._pub_wall) > 64:
            self._pub_wall.pop(next(iter(self._pub_wall)))
        # The state first: it is what the controllers wait for; the rest goes out while they compute.
        self.pub_state.publish(rm.state_msg(self.vehicle, t, state, self.world.last_forces))
        self.pub_clock.publish(rm.clock_msg(t))
        self.pub_thrust.publish(rm.rotor_thrust_msg(self.world.rotor_thrust))
        self.pub_odom.publish(rm.odom_msg(self.vehicle, t, state))

    def report(self, final: bool = False) -> dict[str, str]:
        """The diagnostics values; the percentiles are over the whole run when ``final``, else over
        the last 1000 samples (cheap enough for every periodic report)."""
        c = self.count
        lat, jit = self.latency, self.jitter
        if not final:
            lat, jit = list(islice(reversed(lat), 1000)), list(islice(reversed(jit), 1000))
        wall = (self.wall_end or time.perf_counter()) - self.wall_start if self.wall_start is not None else 0.0
        values = {
            "mode": self.cfg.mode,
            "state": "finished" if self.done else ("running" if self.wall_start is not None else "waiting"),
            "steps": str(c.steps),
            "sim_time": f"{self._now_ns() / 1e9:.6f}",
            "late_steps": str(c.late_steps),
            "stale_replies": str(c.stale_replies),
            "rejected_commands": str(c.rejected_commands),
            "clamped_commands": str(c.clamped_commands),
            "motor_cut_steps": str(c.motor_cut_steps),
            "missed_steps": str(c.missed_steps),
            "terminated": str(self.terminated).lower(),
            "wall_time": f"{wall:.6f}",
            "steps_per_second": f"{c.steps / wall:.1f}" if wall > 0 else "nan",
            "latency_p50_ms": f"{percentile_ms(lat, 50):.4f}",
            "latency_p99_ms": f"{percentile_ms(lat, 99):.4f}",
            "jitter_p50_ms": f"{percentile_ms(jit, 50):.4f}",
            "jitter_p99_ms": f"{percentile_ms(jit, 99):.4f}",
            "rss_mb": f"{rss_mb():.1f}",
            "last_problem": c.last_problem,
        }
        return values

    def publish_diagnostics(self, final: bool = False) -> None:
        values = self.report(final or self.done)
        c = self.count
        bad = c.rejected_commands or c.late_steps or c.motor_cut_steps or c.missed_steps
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN if bad else DiagnosticStatus.OK,
            name="birotor/sim",
            message=c.last_problem or values["state"],
            hardware_id="birotor_sim",
            values=[KeyValue(key=k, value=v) for k, v in values.items()],
        )
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = rm.time_msg(self._now_ns())
        self.pub_diag.publish(msg)
        self.problem_this_step = False

    # --- the run -------------------------------------------------------------------------
    def _on_reset(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self._restart()
        response.success = True
        response.message = f"reset to start {self.cfg.start_state.tolist()}"
        return response

    def _restart(self) -> None:
        self.world.reset(self.cfg.start_state)
        self.k = 0
        self.count.steps = 0
        self.done = False
        self.terminated = False
        self.thrust_time_ns = self.tail_time_ns = None
        self._held_tag = None
        self.held[:] = 0.0
        self._next_diag_ns = 0
        self.awaiting = 0
        self.answered = False
        self._publish_state()

    def _graph_ready(self) -> bool:
        cfg = self.cfg
        if self.pub_state.get_subscription_count() < cfg.wait_for_subscribers:
            return False
        if self.sub_thrust.get_publisher_count() < 1:
            return False
        if self.sub_tail is not None and self.sub_tail.get_publisher_count() < 1:
            return False
        if cfg.wait_for_recorder:
            for pub in (self.pub_thrust, self.pub_odom, self.pub_clock, self.pub_diag):
                if pub.get_subscription_count() < 1:
                    return False
        return True

    def _wait_for_graph(self) -> bool:
        if self.cfg.wait_for_subscribers == 0 and not self.cfg.wait_for_recorder:
            return True
        last_log = time.monotonic()
        ready_since: float | None = None
        while not Stop.requested:
            if self._graph_ready():
                ready_since = ready_since or time.monotonic()
                if time.monotonic() - ready_since >= self.cfg.settle_time:
                    return True
            else:
                ready_since = None
            self.executor_.spin_once(0.02)
            if time.monotonic() - last_log > 5.0:
                last_log = time.monotonic()
                self.get_logger().info(
                    f"waiting for the graph: {self.pub_state.get_subscription_count()}/"
                    f"{self.cfg.wait_for_subscribers} state subscribers, "
                    f"{self.sub_thrust.get_publisher_count()} thrust command publishers"
                )
        return False

    def _advance(self) -> None:
        """One control step with the command of this step, then publish the new state."""
        cmd = self._command()
        state = self.world.step(cmd)
        self.k += 1
        self.count.steps = self.k
        if self.cfg.stop_on_exit and out_of_box(error_state(state, self.cfg.goal)):
            self.terminated = True
            self.done = True
        if self.cfg.steps is not None and self.k >= self.cfg.steps:
            self.done = True
        self.awaiting = self._now_ns()
        self.answered = False
        self._publish_state()
        now = self._now_ns()
        if self.done:
            self.wall_end = time.perf_counter()
            self.publish_diagnostics()
        elif self.problem_this_step or now >= self._next_diag_ns:
            self._next_diag_ns = now + int(self.cfg.diagnostics_period * 1e9)
            self.publish_diagnostics()

    def _lockstep_wait(self) -> None:
        deadline = time.perf_counter() + self.cfg.lockstep_timeout
        spin = self.executor_.spin_once
        while not self.answered:
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                self.count.late_steps += 1
                self._problem(f"late step {self.k}: no answer within {self.cfg.lockstep_timeout:g} s")
                return
            spin(min(remaining, 0.1))
            if Stop.requested:
                return

    def _raise_priority(self) -> None:
        prio = self.cfg.realtime_priority
        if prio <= 0:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except (OSError, AttributeError) as exc:
            self.get_logger().warning(f"realtime_priority {prio}: SCHED_FIFO not permitted ({exc}); normal scheduling")

    def run(self) -> int:
        if not self._wait_for_graph():
            return 0
        self._raise_priority()
        steps = "forever" if self.cfg.steps is None else f"{self.cfg.steps} steps"
        self.get_logger().info(f"running {self.cfg.mode}, {steps}, from {self.cfg.start_state.tolist()}")
        self._restart()
        self.publish_diagnostics()
        self.wall_start = time.perf_counter()
        lockstep = self.cfg.mode == "lockstep"
        period = self.cfg.sim.dt
        next_tick = time.perf_counter() + period
        last_tick: float | None = None
        while not Stop.requested:
            if self.done:
                if self.cfg.exit_when_done:
                    break
                self.executor_.spin_once(0.1)  # idle: a reset service call restarts
                if not self.done:
                    self.wall_start = time.perf_counter()
                    next_tick = time.perf_counter() + period
                    last_tick = None
                continue
            if lockstep:
                self._lockstep_wait()
                if Stop.requested:
                    break
                self._advance()
                continue
            remaining = next_tick - time.perf_counter()
            if remaining > 0:
                self.executor_.spin_once(min(remaining, 0.1))
                continue
            now = time.perf_counter()
            if last_tick is not None:
                self.jitter.append(abs((now - last_tick) - period))
            if now - next_tick > period:
                self.count.missed_steps += 1
            last_tick = now
            self._advance()
            next_tick += period
        if self.wall_end is None:
            self.wall_end = time.perf_counter()
        self.publish_diagnostics(final=True)
        r = self.report(final=True)
        self.get_logger().info(
            f"{r['state']}: {r['steps']} steps, {r['steps_per_second']} steps/s, {r['late_steps']} late, "
            f"{r['rejected_commands']} rejected, {r['clamped_commands']} clamped, {r['motor_cut_steps']} motor cuts"
        )
        return 0

    def close(self) -> None:
        # The run's last messages must reach the recorder before this process goes away.
        for pub in (self.pub_clock, self.pub_state, self.pub_thrust, self.pub_odom, self.pub_diag):
            try:
                pub.wait_for_all_acked(Duration(seconds=2))
            except Exception:  # best effort at shutdown
                pass


def main(args: list[str] | None = None) -> int:
    """Entry point of the sim node (``birotor node sim``, ros_pkgs' executable)."""
    return node_main(SimNode, args, "sim node")


if __name__ == "__main__":
    sys.exit(main())
