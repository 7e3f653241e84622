"""Shared rclpy plumbing of the graph's nodes: QoS profiles, the lean executor, parameter
helpers, the process ``main`` (:func:`node_main`), resident memory.

The nodes (:mod:`sim_node.node`, :mod:`controller_nodes.node`, :mod:`controller_nodes.mux`,
:mod:`runlog.recorder_node`) are thin adapters over rclpy-free cores; everything they share
with rclpy lives here. (The names stay importable from :mod:`sim_node.node`, their first home.)

Start-up (:func:`node_main`): whatever refuses a node before it runs (a bad parameter, a typo in a
parameter's name, a ``--ros-args`` rule or params file rcl cannot parse, a name rclpy refuses) is one
line on stderr and exit code 2, with nothing created; ``NAME --help`` before any ``--ros-args`` prints
the node's parameters (:func:`node_usage`) without starting ROS.

Profiling: with ``BIROTOR_PROFILE=DIR`` in the environment (the graph's processes inherit it)
:func:`node_main` runs ``node.run()`` under cProfile and writes ``DIR/<node name>.prof``.
"""

from __future__ import annotations

import faulthandler
import gc
import importlib
import json
import os
import re
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any, TypeVar, overload

import rclpy
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.clock import ClockType
from rclpy.exceptions import InvalidTopicNameException, NameValidationException, ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.expand_topic_name import expand_topic_name
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.time import Time
from rclpy.validate_full_topic_name import validate_full_topic_name
from rclpy.validate_topic_name import validate_topic_name

from birotor import stacks_on_sigusr1
from sim_node import ros_messages as rm
from sim_node.params import VehicleParams


# --- QoS ------------------------------------------------------------------------------------
def _reliable(depth: int, durability: DurabilityPolicy = DurabilityPolicy.VOLATILE) -> QoSProfile:
    """Reliable keep-last of ``depth``: every profile below differs only in depth and durability."""
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE, durability=durability,
                      history=HistoryPolicy.KEEP_LAST)


# Reliable, volatile, depth 10: a control loop has one or two messages in flight.
RELIABLE = _reliable(10)
# The recorder's subscriptions: seconds of messages of slack for a reader on a busy machine
# (keep-last drops the oldest sample of a full reader queue, whatever the reliability).
RECORDING = _reliable(2000)
# The writers of recorded topics (the sim's outputs, the mux's commands): a reliable keep-last
# writer drops its oldest unacknowledged sample when its history is full, so a recorder that lags
# more than ``depth`` samples behind (a loaded machine) would lose messages; 1000 = 10 s of steps.
# Readers that keep up (the controllers) ack at once: no cost on the loop.
RECORDED = _reliable(1000)
# The simulator's command subscriptions. Keep-last history is one queue per topic, shared by all
# its writers: with depth 10 a flood from one publisher (10,000 messages in a second) overwrote
# the real controller's answers before the sim took them, and the motors were cut. Depth 1000
# holds a flood's messages until the sim has taken (and rejected) them, so the legitimate answer
# is delayed behind them (the sim takes ~10^4 messages/s) instead of dropped. The trade-off: a
# larger flood than that is still dropped oldest-first, and a deep queue only ever holds
# messages while someone floods it (a controller has one in flight); memory is bounded
# (1000 x ~100 bytes per topic).
COMMANDS = _reliable(1000)
LATCHED = _reliable(1, DurabilityPolicy.TRANSIENT_LOCAL)
DIAGNOSTICS_TOPIC = "/diagnostics"
DEFAULT_NAMESPACE = "/" + rm.NAMESPACE


def process_threads() -> list[int]:
    """The thread ids of this process now (Linux ``/proc/self/task``; ``[0]``, the calling thread,
    where there is none). Scheduling settings are per thread on Linux, and the DDS threads exist
    once the node does: :func:`realtime_scheduling` and the recorder's ``lower_priority`` walk these."""
    task = "/proc/self/task"
    return [int(t) for t in os.listdir(task)] if os.path.isdir(task) else [0]


def realtime_scheduling(node: Node, priority: int) -> bool:
    """SCHED_FIFO at ``priority`` for every thread of this process; 0 leaves the scheduling alone.

    Every thread, not only the caller: a message reaches the node's own thread through the DDS
    middleware's receive thread (Fast DDS: ``dds.shm.*``), and on a loaded machine that thread
    at normal priority waits behind any busy process. Measured in a 30 s realtime flight beside
    two busy loops: command latency p99 10.8-11.4 ms with the sim's main thread alone in
    SCHED_FIFO, 1.45-1.52 ms with every thread of the sim, the controller and the mux (README,
    "Speed of the graph"). Where it is not permitted (no CAP_SYS_NICE, RLIMIT_RTPRIO 0) the node
    warns and keeps normal scheduling; returns whether the change was made."""
    if priority <= 0:
        return False
    try:
        for tid in process_threads():
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            except ProcessLookupError:  # a thread that has just ended
                pass
    except (OSError, AttributeError) as exc:
        node.get_logger().warning(f"realtime_priority {priority}: SCHED_FIFO not permitted ({exc}); "
                                  "normal scheduling")
        return False
    return True


def stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


# --- executor -------------------------------------------------------------------------------
SERVICE_POLL_S = 0.05  # wall s between waits that include the services (LeanExecutor)


class LeanExecutor:
    """Serve one node's subscriptions, services and timers from one thread, with little overhead.

    ``spin_once(timeout)`` waits once and then serves *every* ready entity (subscriptions in
    creation order, one message each), calling callbacks directly. rclpy's
    ``SingleThreadedExecutor`` builds a task, a timeout timer and a fresh wait set per
    callback: about 480 us per ping-pong round trip here against 130 us with this one.
    Callback groups, coroutines, guard conditions and QoS-event waitables are not served
    (none of the graph's nodes uses them). Relies on rclpy's pybind11 ``WaitSet`` (pinned
    rclpy, constraints.txt).

    Services (``reset``, and the parameter services ``ros2 param`` talks to) are waited for
    only once every ``SERVICE_POLL_S`` (a request waits at most that long plus one wait):
    each entity in the wait set costs every spin, and seven services cost 24 us a spin
    here, several spins a step, on the lockstep loop's critical path. Subscriptions the node
    marks ``slow`` (:meth:`serve_slowly`: a few messages a second, e.g. the mux's ``mux/select``
    and ``/diagnostics``) are served on the same cadence; ``spin_once(..., everything=True)``
    serves them and the services at once.
    """

    def __init__(self, node: Node) -> None:
        self.node = node
        self._key: tuple[tuple[Any, ...], ...] | None = None
        self._slow_marked: list[Any] = []  # subscriptions served every SERVICE_POLL_S (serve_slowly)
        self._slow: list[Any] = []
        self._subs: list[Any] = []
        self._srvs: list[Any] = []
        self._tmrs: list[Any] = []
        self._ws: Any = None
        self._next_service_poll = 0.0

    def _entities(self) -> tuple[tuple[Any, ...], ...]:
        # The entities themselves, not their count: one subscription destroyed and another created
        # keep the count. Holding them (not their ids, which a new object may reuse) and comparing
        # tuples (identity first, in C) costs a fraction of a microsecond a spin.
        n = self.node
        return tuple(n._subscriptions), tuple(n._services), tuple(n._timers)

    def serve_slowly(self, subscription: Any) -> None:
        """Serve ``subscription`` every ``SERVICE_POLL_S`` only (and at ``everything=True``), not
        at every spin: for a low-rate topic beside a node's loop."""
        self._slow_marked.append(subscription)
        self._key = None

    def _rebuild(self) -> None:
        n = self.node
        subs = list(n._subscriptions)

        def slow(s: Any) -> bool:
            return any(s is m for m in self._slow_marked)

        self._subs, self._slow = [s for s in subs if not slow(s)], [s for s in subs if slow(s)]
        self._srvs, self._tmrs = list(n._services), list(n._timers)
        self._ws = _rclpy.WaitSet(len(subs), 0, len(self._tmrs), 0, len(self._srvs), 0, n.context.handle)
        self._key = self._entities()

    def spin_once(self, timeout_sec: float, everything: bool = False) -> int:
        """Wait up to ``timeout_sec`` (0: poll) and serve what is ready; returns the number served.
        ``everything``: the slow subscriptions and the services too, whatever the cadence."""
        n = self.node
        if self._key != self._entities():
            self._rebuild()
        if not n.context.ok():
            raise ExternalShutdownException()
        ws = self._ws
        ws.clear_entities()
        for s in self._subs:
            ws.add_subscription(s.handle)
        for t in self._tmrs:
            ws.add_timer(t.handle)
        poll_slow = False
        if self._srvs or self._slow:
            now = time.monotonic()
            if everything or now >= self._next_service_poll:
                self._next_service_poll = now + SERVICE_POLL_S
                poll_slow = True
                for s in self._srvs:
                    ws.add_service(s.handle)
                for s in self._slow:
                    ws.add_subscription(s.handle)
        ws.wait(max(0, int(timeout_sec * 1e9)))
        served = 0
        ready = ws.get_ready_entities("subscription")
        if ready:
            for s in (self._subs + self._slow) if poll_slow else self._subs:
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
        if poll_slow and self._srvs:
            ready_s = ws.get_ready_entities("service")
            for s in self._srvs:
                if s.handle.pointer in ready_s:
                    request, header = s.handle.service_take_request(s.srv_type.Request)
                    if header is not None:
                        s.send_response(s.callback(request, s.srv_type.Response()), header)
                        served += 1
        return served


def short_of_readers(writers: list[Any], need: int) -> list[str]:
    """The topics of ``writers`` that have matched fewer than ``need`` readers (seen from the writer's
    side: the readers its samples reach); for :func:`wait_while_missing`."""
    return [w.topic_name for w in writers if w.get_subscription_count() < need]


def wait_while_missing(node: Node, executor: LeanExecutor, missing: Callable[[], list[str]], what: str) -> None:
    """Serve ``node`` until ``missing()`` (the topics still lacking their ``what``) is empty or a
    stop is requested; every 5 s its log says which are still missing. The start-up waits of the
    mux (its sources, its outputs' readers) and of the controller (its commands' readers)."""
    last_log = time.monotonic()
    while not Stop.requested and missing():
        executor.spin_once(0.02)
        if time.monotonic() - last_log > 5.0:
            last_log = time.monotonic()
            node.get_logger().info(f"waiting for {what} on {missing()}")


# --- sim time -------------------------------------------------------------------------------
class SimClock:
    """``use_sim_time`` without rclpy's own ``/clock`` subscription.

    INTERFACES.md: every node runs with ``use_sim_time``. rclpy's time source would subscribe
    ``/clock`` in each node: one more delivery per step for the sim to make (the recorder
    records ``/clock`` already; the others have the sim time in what they receive). So, when
    ``use_sim_time`` is true, that subscription is dropped and the node sets its ROS clock
    itself (:meth:`set`, about 6 us, after the step's critical work) from the stamps it
    handles: the sim from its step, the controller from the states, the mux from the answers'
    tags, the recorder from the stamps it records. ``use_sim_time`` false: nothing changes.
    """

    PERIOD_NS = 100_000_000  # the clock is moved on every 0.1 s of sim time (or back at once)

    def __init__(self, node: Node) -> None:
        source = node._time_source  # rclpy's TimeSource (pinned rclpy, constraints.txt)
        self.active = bool(source.ros_time_is_active)
        if self.active and source._clock_sub is not None:
            node.destroy_subscription(source._clock_sub)
            source._clock_sub = None
        self._clock: Any = node.get_clock()  # a ROSClock: set_ros_time_override
        self._last = -1
        # Switching use_sim_time at run time would make rclpy subscribe /clock again (one more
        # delivery a step, two writers of the clock): it is fixed at start-up like every parameter.
        node.add_on_set_parameters_callback(_refuse_use_sim_time)

    def set(self, t_ns: int) -> None:
        """The node's ROS clock to ``t_ns``, at most once every :attr:`PERIOD_NS` of sim time
        (a set costs ~6 us and nothing in the graph's nodes reads their clock between steps;
        the 0.1 s resolution is what log stamps and a user's query need); backwards at once."""
        if self.active and (t_ns - self._last >= self.PERIOD_NS or t_ns < self._last):
            self._last = t_ns
            self._clock.set_ros_time_override(Time(nanoseconds=t_ns, clock_type=ClockType.ROS_TIME))


def _refuse_use_sim_time(params: list[Any]) -> SetParametersResult:
    if any(p.name == "use_sim_time" for p in params):
        return SetParametersResult(successful=False, reason="use_sim_time is fixed at start-up (ros_util.SimClock)")
    return SetParametersResult(successful=True)


def status_identity(node: Node, task: str) -> tuple[str, str]:
    """(name, hardware_id) of a node's diagnostic_msgs status: ``<namespace>/<task>`` (unique in
    the graph, so a second vehicle under another namespace is told apart; ``birotor/sim`` by
    default) and the vehicle, i.e. the namespace."""
    ns = node.get_namespace().strip("/")
    return (f"{ns}/{task}" if ns else task), (ns or node.get_name())


T = TypeVar("T")


# --- parameters -----------------------------------------------------------------------------
@overload
def param(node: Node, name: str, default: Any, check: Callable[[Any, str], T], description: str,
          read_only: bool = True) -> T: ...
@overload
def param(node: Node, name: str, default: Any, check: None, description: str, read_only: bool = True) -> Any: ...
def param(node: Node, name: str, default: Any, check: Callable[[Any, str], Any] | None, description: str,
          read_only: bool = True) -> Any:
    """Declare ``name`` (any type: YAML writes 4 for 4.0) and return its value, through ``check``
    (``as_float`` ...: a wrong type is a ValueError naming the parameter) unless that is None.

    ``description`` is what ``ros2 param describe`` (and ``birotor node NAME --help``) shows.
    Read-only unless said otherwise: the nodes read their parameters once at start-up, so
    ``ros2 param get/list/dump`` show them and ``ros2 param set`` is refused (by rclpy: "read-only
    parameter") rather than accepted and ignored."""
    node.declare_parameter(name, default, ParameterDescriptor(
        name=name, description=description, dynamic_typing=True, read_only=read_only))
    value = node.get_parameter(name).value
    return value if check is None else check(value, name)


def vehicle_from_parameters(node: Node) -> VehicleParams:
    """The vehicle of the sim and the controller nodes: ``tail`` (bool) and ``vehicle_json`` (a JSON
    object of VehicleParams fields; "" = Table 4.2)."""
    tail = param(node, "tail", False, as_bool, "true: the vehicle with the torque-actuated tail (thesis Table 4.2)")
    text = param(node, "vehicle_json", "", as_str,
                 "JSON object of VehicleParams fields overriding Table 4.2; \"\" = as specified")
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


def parameter_overrides(node: Node) -> list[str]:
    """The names of the parameters given to ``node`` (``-p name:=...``, params files), declared or not."""
    # rclpy keeps them in _parameter_overrides (pinned rclpy, constraints.txt); Jazzy has no public getter.
    return list(getattr(node, "_parameter_overrides", {}))


# Parameters rclpy declares on every node itself (not the node's own, and not in its --help).
ROS_OWN_PARAMETERS = frozenset({"start_type_description_service"})


def check_parameters(node: Node) -> None:
    """Reject a parameter override (``-p name:=...`` or a params file) the node does not declare:
    rclpy ignores one silently, so a typo (``comand_timeout``) would fly with the default."""
    overrides = parameter_overrides(node)  # use_sim_time is declared by every node
    accepted = [re.compile(p) for p in getattr(node, "ACCEPTED_UNDECLARED", ())]  # e.g. the mux's
    unknown = sorted(name for name in overrides
                     if not node.has_parameter(name) and not any(p.fullmatch(name) for p in accepted))
    qos = [name for name in unknown if name.startswith("qos_overrides.")]
    if qos:
        raise ValueError(f"{qos[0]}: this node takes no QoS overrides (its QoS is fixed: birotor/ros_util.py "
                         "explains each profile)")
    if unknown:
        declared = sorted(n for n in node._parameters if n not in ROS_OWN_PARAMETERS)
        raise ValueError(f"unknown parameter{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} "
                         f"(this node's parameters: {', '.join(declared)})")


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


def as_str(value: Any, name: str) -> str:
    """A string parameter's value. A value YAML reads as another type (``output:=true``,
    ``select`` set to 5) is refused, not turned into its text (``True``)."""
    if isinstance(value, str):
        return value
    hint = ""
    if isinstance(value, (bool, int, float)):  # -p output:=true: YAML's reading of the text
        text = str(value).lower() if isinstance(value, bool) else str(value)
        kind = {bool: "a boolean", int: "an integer", float: "a number"}[type(value)]
        hint = f" (YAML reads {text} as {kind}; quote it for the text: -p \"{name}:='{text}'\")"
    raise ValueError(f"parameter {name} must be a string, got {value!r}{hint}")


def check_topic(node: Node, name: str, topic: str, suffix: str = "") -> None:
    """Refuse (ValueError naming parameter ``name``) a topic that a parameter gives and that rclpy
    would refuse (a traceback) when the node creates it: ``topic`` itself, or with ``suffix`` the
    topic ``topic/suffix`` (``topic`` a prefix, as the controller's and the mux's ``output``, which
    must also be relative: :func:`sim_node.protocol.check_output_prefix`, in their configurations)."""
    kind = "topic prefix" if suffix else "topic name"
    full = f"{topic}/{suffix}" if suffix else topic
    try:
        validate_topic_name(full)
        validate_full_topic_name(expand_topic_name(full, node.get_name(), node.get_namespace()))
    except (InvalidTopicNameException, ValueError, _rclpy.RCLError) as exc:
        reason = str(exc).splitlines()[0].removeprefix("Invalid topic name: ").rstrip(":")
        raise ValueError(f"parameter {name}: {topic!r} is not a valid {kind} ({reason}: {full!r})") from None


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


def _run(node: Any) -> int:
    prof_dir = os.environ.get("BIROTOR_PROFILE", "")
    if not prof_dir:
        return int(node.run() or 0)
    import cProfile

    profile = cProfile.Profile()
    try:
        return int(profile.runcall(node.run) or 0)
    finally:
        Path(prof_dir).mkdir(parents=True, exist_ok=True)
        profile.dump_stats(str(Path(prof_dir) / f"{node.get_name()}.prof"))


# What refuses a node at start-up, each a one-line error and exit 2 (node_main): the nodes' own
# checks (ValueError, OSError: a file), and rcl's and rclpy's: --ros-args rules and params files rcl
# cannot parse, parameter overrides of the wrong type (use_sim_time:=1), names it refuses (RCLError,
# ParameterException and NameValidationException with their subclasses). Anything else is a bug:
# its traceback stays.
STARTUP_ERRORS: tuple[type[BaseException], ...] = (
    ValueError, OSError, _rclpy.RCLError, ParameterException, NameValidationException)
# rcl's source locations in its messages (", at /project/src/rcl/arguments.c:352"): nothing for a user.
_RCL_LOCATION = re.compile(r"\s*,\s*at \S+\.(?:c|cc|cpp|h|hpp):\d+")


def one_line(exc: BaseException) -> str:
    """``exc``'s message on one line: rclpy's name errors lose the line with the caret under the
    bad character, rcl's lose their source locations."""
    lines = [line for line in str(exc).splitlines() if line.strip() and set(line.strip()) != {"^"}]
    return " ".join(_RCL_LOCATION.sub("", " ".join(lines)).split()) or type(exc).__name__


def wants_help(argv: list[str]) -> bool:
    """``-h`` / ``--help`` among the arguments before ``--ros-args`` (``argv[0]`` is the program)."""
    for arg in argv[1:]:
        if arg == "--ros-args":
            return False
        if arg in ("-h", "--help"):
            return True
    return False


class DeclaredParameters:
    """Stands in for the node in a node module's ``config_from_parameters`` (:func:`node_usage`):
    records every parameter declared, in order, and answers its default. No ROS is started (also
    what tests/test_node_startup.py compares birotor_bringup's config/birotor.yaml with)."""

    def __init__(self) -> None:
        self.declared: dict[str, Any] = {"use_sim_time": False}  # rclpy's own, declared by every node
        self.descriptions: dict[str, str] = {  # (rclpy's own parameter; SimClock sets the clock)
            "use_sim_time": "sim time, set from the stamps the node handles (no /clock subscription)"}

    def declare_parameter(self, name: str, value: Any = None, descriptor: Any = None,
                          ignore_override: bool = False) -> Any:
        self.declared.setdefault(name, value)
        self.descriptions.setdefault(name, getattr(descriptor, "description", ""))
        return SimpleNamespace(value=self.declared[name])

    def get_parameter(self, name: str) -> Any:
        return SimpleNamespace(value=self.declared[name])

    def has_parameter(self, name: str) -> bool:
        return name in self.declared

    def get_name(self) -> str:
        return "node"

    def get_namespace(self) -> str:
        return DEFAULT_NAMESPACE


def _yaml_text(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, str):
        return value if value else '""'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_yaml_text(v) for v in value) + "]"
    return str(value)


def node_usage(module_name: str, prog: str) -> str:
    """``--help`` of a node: a usage line, the first paragraph of its module's documentation and its
    parameters with their defaults, as its ``config_from_parameters`` declares them (run on
    :class:`DeclaredParameters`: nothing of ROS is started)."""
    module = importlib.import_module(module_name)
    doc = (module.__doc__ or "").strip().split("\n\n")[0]
    doc = re.sub(r":\w+:`~?([^`]+)`", r"\1", doc).replace("``", "")
    lines = [f"usage: {prog} [-h] [--ros-args [-p NAME:=VALUE ...] [--params-file FILE.yaml] "
             "[-r __ns:=/NAMESPACE] [-r __node:=NAME] ...]", "", doc, ""]
    mapping = getattr(module, "config_from_parameters", None)
    if mapping is not None:
        recorder = DeclaredParameters()
        required = ""
        try:
            mapping(recorder)
        except ValueError as exc:  # a parameter that must be given (the recorder's out): declared all the same
            required = str(exc)
        lines.append("parameters (-p NAME:=VALUE or a params file, ros__parameters layout), default, description:")
        defaults = {name: _yaml_text(value) for name, value in recorder.declared.items()}
        width = max(len(n) for n in defaults)
        value_width = max(len(v) for v in defaults.values())
        lines += [f"  {name:<{width}} {value:<{value_width}}  {recorder.descriptions[name]}".rstrip()
                  for name, value in defaults.items()]
        if required:
            lines.append(f"({required})")
        lines.append("")
    lines.append(f"The whole description: python -m pydoc {module_name}")
    return "\n".join(lines) + "\n"


def _init_rclpy(args: list[str] | None) -> None:
    """``rclpy.init``; when rcl refuses the arguments its own log line ("Failed to parse global
    arguments") is dropped: the caller's one-line error says it, with rcl's reason. Anything rcl
    printed on a successful start is passed on."""
    sys.stderr.flush()
    saved = os.dup(2)
    failed = False
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        except _rclpy.UnknownROSArgsError as exc:  # e.g. `--ros-args --bogus`: rclpy's message is the bare list
            failed = True
            unknown = str(exc).strip("[]").replace("'", "")  # (its message is the Python list's repr)
            raise ValueError(f"unknown ROS argument(s) after --ros-args: {unknown} (those rcl "
                             "takes: -p NAME:=VALUE, -r FROM:=TO, --params-file FILE, --log-level LEVEL, "
                             "-e/--enclave NAME)") from None
        except BaseException:
            failed = True
            raise
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if not failed:
                captured.seek(0)
                text = captured.read()
                if text:
                    os.write(2, text)


def node_main(build: Callable[[], Any], args: list[str] | None, what: str) -> int:
    """Common ``main``: rclpy.init, build the node, then ``node.run()`` until done or SIGINT/SIGTERM,
    and a clean shutdown. A start refused (:data:`STARTUP_ERRORS`: a bad parameter or argument) is a
    one-line error and exit 2, and the node never built is not closed (the recorder's file is not
    touched). ``-h``/``--help`` before any ``--ros-args``: :func:`node_usage`, exit 0, no ROS."""
    argv = list(sys.argv if args is None else args)
    if wants_help(argv):
        module = getattr(build, "__module__", "__main__")
        prog = Path(argv[0]).name if argv else what
        sys.stdout.write(node_usage(module, prog))
        sys.stdout.flush()
        return 0
    Stop.install()
    stacks_on_sigusr1()  # also for ros_pkgs' installed executables, which do not start in birotor.cli
    node = None
    started = False
    code = 0
    try:
        try:
            _init_rclpy(args)
            node = build()
            check_parameters(node)
        except STARTUP_ERRORS as exc:
            print(f"{what}: error: {one_line(exc)}", file=sys.stderr, flush=True)
            code = 2
            return code
        started = True
        # Everything imported and built so far lives for the whole process: keep it out of the
        # cyclic collector, whose full passes would otherwise stall the loop for milliseconds.
        gc.freeze()
        code = _run(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        try:
            if node is not None and started:
                node.close()  # the node's own ending (the recorder finishes its file here)
        finally:
            _arm_teardown_watchdog(lambda: code, what)  # what is left is the middleware's teardown
            try:
                if node is not None:
                    node.destroy_node()
            finally:
                rclpy.try_shutdown()
    return code


# Wall s the middleware's teardown may take before the process ends without it (inside the 5 s
# SIGINT wait of birotor.graph.Graph.stop, so a stopped node still exits on its own; a normal teardown
# takes well under 1 s).
TEARDOWN_LIMIT_S = 3.0


def _arm_teardown_watchdog(code: Callable[[], int], what: str) -> None:
    """End the process if destroying the node and shutting rclpy down hangs for TEARDOWN_LIMIT_S.

    Everything the node had to do is done by then (``close``: the recorder's file is complete), and
    only the DDS participant's destruction is left. Once (2026-12-17, an installed ``cmd_mux``) it did
    not return within 30 s of SIGINT, which left a process behind for whoever started the graph to
    kill. The watchdog prints every thread's stack (the Python frames waiting in the middleware) and
    exits with the run's own code; a daemon thread, so a normal teardown never waits for it."""

    def expire() -> None:
        print(f"{what}: the middleware's teardown did not end within {TEARDOWN_LIMIT_S:.0f} s; "
              "exiting without it (the stacks follow)", file=sys.__stderr__ or sys.stderr, flush=True)
        try:
            faulthandler.dump_traceback(file=sys.__stderr__ or sys.stderr, all_threads=True)
        finally:
            os._exit(code())

    timer = threading.Timer(TEARDOWN_LIMIT_S, expire)
    timer.daemon = True
    timer.start()
