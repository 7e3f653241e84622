"""The command mux: several controllers, one vehicle (after twist_mux's conventions).

Every source (a controller) publishes on its own topics, ``<topic>/thrust`` and, with tail,
``<topic>/tail_torque`` (default ``<topic>`` = ``controllers/<name>/cmd``); the mux forwards the
*active* source to ``<output>/thrust`` / ``<output>/tail_torque`` (default ``cmd/...``, the
simulator's input; ``output`` is a relative prefix, as the controller node's: the vehicle's topics
follow the node's namespace; a source's ``topic`` may be absolute). Every topic a parameter names is
checked at start-up: one rclpy would refuse is a one-line error. As in twist_mux each source has a
``priority`` and a ``timeout``: a source is alive while its last message is younger than its
timeout, and the active source is the selected one if alive, else the alive source of highest
priority (ties: order of ``sources``), so a controller that dies falls back to the next. Unlike
twist_mux the timeout is wall time (steady clock): in lockstep sim time stops while the simulator
waits for a dead controller, so only wall time can tell that it is dead.

Sources: ``sources`` + ``<name>.topic|priority|timeout``, or twist_mux's ``topics.<name>.*`` layout.
Selection, live: the topic ``mux/select`` (std_msgs/String, a source name; "" = by priority),
the parameter ``select`` (settable at run time), or a schedule: ``swap_at`` (sim seconds) and
``swap_to`` switch to ``swap_to`` with the first answer to a state stamped at or after
``swap_at`` (deterministic: the step is known by the answer's tag, see
:mod:`sim_node.node`). The active source's name is published on ``mux/active`` (latched) and,
at each switch, a status on ``/diagnostics`` (recorded in the run file; name: the node's
namespace and ``mux``, ``birotor/mux``; hardware_id: the namespace,
``birotor``): values ``active``, ``previous``, ``reason`` (``selected`` | ``timeout fallback`` |
``recovered`` | ``no source alive``), ``switches``; level WARN for a fallback or no source.
Once a second of sim time a periodic status says how things stand now (``active``,
``selected``, ``switches``, ``forwarded``, ``alive.<source>``; WARN while no source is alive
or a fallback flies; periodic reports follow the answers' tags, so a source that does not tag
its answers gets the switch reports only). Its stamp is the newest answer's tag (sim time: the
mux has no /clock of its own), so the run file dates it at the step the switch took effect. The
``select`` parameter follows every selection (by topic, by the schedule, at a new run); it is
set in the loop, after the answers are served. When a switch is due the loop first serves
every queued message, so that a stalled mux does not judge a source dead whose answers wait.

No step is lost or doubled by a swap: every controller answers every state; the mux keeps
each source's latest answer (tail torque and thrust: a source's tail torque is held until its
thrust comes and the two are forwarded together, tail first) and, on a switch, forwards the
new source's latest answer at once if it answers a state not yet forwarded; an answer whose
tag was already forwarded is dropped (the simulator would count it stale anyway), except a
source's repeated answer to state 0 while that is the newest forwarded: the controllers' start-up
retry (:data:`controller_nodes.answering.START_RETRY_S`), for a first answer that was lost. A state
stamped 0 starts a new run: the forwarded-tag memory, the selection and the schedule start again. The outputs are opened
only once every source's thrust topic has a publisher (``wait_for_sources``, default true), and
the first answer is forwarded only once each output has matched ``wait_for_subscribers`` readers
(default 0; ``birotor fly``: 2, the sim's and the recorder's): discovery completes on each side
at its own moment, and a sample written before the writer matched a reader never reaches it, so
the recorder could miss the answer to state 0 though the sim saw the mux. Answers that come
meanwhile are held, and the latest forwarded when the outputs open. With ``wait_for_recorder``
(``birotor fly`` and the launch graph, when recorded) ``/diagnostics`` must also have matched a
reader besides the mux's own subscription (the recorder's), and the reports made meanwhile (the
first switch, ``None -> pd: selected``, and the periodic report at sim time 0) are held too and
sent once the outputs open: before, a run file could lack them (1 in 18 flights, 2026-12-17).
A source is alive by its thrust messages (and, from the first answer to a state stamped 0,
for one timeout before its own first one: a slow starter is not skipped for a faster backup). Once
the simulator's status on ``/diagnostics`` (``<namespace>/sim``) says its run is ``finished``, the
sources' silence is expected and no timeout is judged until a new run's answers come
(:meth:`controller_nodes.mux_core.MuxCore.run_finished`): before, every run file ended with a
``no source alive`` WARN, recorded while the recorder drained. Likewise while it says its lockstep run
is ``paused`` (held back by a lagging recorder): no timeout is judged until an answer to a later state
comes or the sim says ``running`` again, and the pause's wall time is then not counted as any source's
silence (:meth:`~controller_nodes.mux_core.MuxCore.sim_paused`); before, a recorder stalled past the
timeout recorded a ``no source alive`` switch and a ``selected`` one. Messages are
forwarded serialized, as they came (``raw=True``: no decoding on the loop's critical path).
The selection and forwarding logic is :class:`controller_nodes.mux_core.MuxCore` (no rclpy).
"""

from __future__ import annotations

import re
import sys
from collections import deque
from functools import partial
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64, Float64MultiArray, String

from birotor.ros_util import (
    DEFAULT_NAMESPACE,
    DIAGNOSTICS_TOPIC,
    LATCHED,
    RECORDED,
    RELIABLE,
    LeanExecutor,
    SimClock,
    Stop,
    as_bool,
    as_float,
    as_int,
    as_str,
    check_topic,
    node_main,
    param,
    parameter_overrides,
    realtime_scheduling,
    short_of_readers,
    stamp_ns,
    status_identity,
    wait_while_missing,
)
from controller_nodes.mux_core import MuxConfig, MuxCore, MuxSource

__all__ = ["MuxConfig", "MuxNode", "MuxSource", "config_from_parameters", "main"]


_TWIST_MUX_KEY = re.compile(r"topics\.([^./]+)\.(topic|priority|timeout)")
# Reports kept while the outputs are not yet open (MuxNode.run): a switch or two and the report at
# sim time 0 in practice; the oldest are dropped past this (a mux that never opens).
HELD_REPORTS = 100


def config_from_parameters(node: Node) -> MuxConfig:
    """The one mapping of the mux's ROS parameters onto :class:`MuxConfig`.

    ``sources`` (names), then per source ``<name>.topic``, ``<name>.priority`` (default: the
    earlier in ``sources``, the higher), ``<name>.timeout`` (wall s, default 0.5). twist_mux's
    own layout is accepted too: ``topics.<name>.topic|priority|timeout`` without ``sources``
    (the sources are then the names under ``topics``, in the order given).
    """
    overrides = parameter_overrides(node)
    twist_mux = list(dict.fromkeys(m.group(1) for k in overrides if (m := _TWIST_MUX_KEY.fullmatch(k))))
    if twist_mux and "sources" in overrides:
        raise ValueError("give the sources either as sources + <name>.* or as twist_mux's topics.<name>.*, not both")
    prefix = "topics." if twist_mux else ""
    names = param(node, "sources", twist_mux or ["pd"], None,
                  "controller names, highest priority first (their parameters: <name>.topic, .priority, .timeout)")
    if names is None:  # sources:=[] (an empty list has no parameter type: rclpy gives no value)
        raise ValueError("parameter sources must name at least one source, e.g. sources:=[pd, policy]")
    if not isinstance(names, (list, tuple)) or not all(isinstance(n, str) for n in names):
        raise ValueError(f"parameter sources must be a list of names, got {names!r}")
    if len(set(names)) != len(names):  # before the per-source parameters are declared (twice)
        raise ValueError(f"source names must be unique, got {list(names)}")
    sources = []
    for i, name in enumerate(names):
        topic_param = f"{prefix}{name}.topic"
        source = MuxSource(
            name=name,
            topic=param(node, f"{prefix}{name}.topic", f"controllers/{name}/cmd", as_str,
                        "topic prefix of this source's commands: <topic>/thrust, <topic>/tail_torque"),
            priority=param(node, f"{prefix}{name}.priority", len(names) - i, as_int,
                           "the higher, the more preferred: the selected source if alive, else the highest alive"),
            timeout=param(node, f"{prefix}{name}.timeout", 0.5, as_float,
                          "wall seconds without a message after which this source is dead (fallback)"),
        )
        # Any topic the source's controller may publish on (absolute ones too, as twist_mux takes).
        check_topic(node, topic_param, source.topic, suffix="thrust")
        sources.append(source)
    cfg = MuxConfig(
        sources=tuple(sources),
        tail=param(node, "tail", False, as_bool, "true: also forward the tail torque"),
        select=param(node, "select", "", as_str,
                     "the selected source, \"\" = by priority; live (also topic mux/select)",
                     read_only=False),  # MuxNode._on_parameters
        swap_at=param(node, "swap_at", -1.0, as_float, "sim seconds of a scheduled swap to swap_to; < 0 = none"),
        swap_to=param(node, "swap_to", "", as_str, "the source a scheduled swap selects"),
        output=param(node, "output", "cmd", as_str,
                     "relative prefix forwarded to: <output>/thrust, <output>/tail_torque"),
        wait_for_sources=param(node, "wait_for_sources", True, as_bool,
                               "wait until every source's command topic has a publisher before forwarding"),
        wait_for_subscribers=param(node, "wait_for_subscribers", 0, as_int,
                                   "readers each output must match before the first forward"),
        wait_for_recorder=param(node, "wait_for_recorder", False, as_bool,
                                "also wait for a /diagnostics reader (a recorder) before forwarding"),
        realtime_priority=param(node, "realtime_priority", 0, as_int,
                                "1..99: SCHED_FIFO for every thread (needs CAP_SYS_NICE); 0 = normal"),
    )
    # The outputs are created only once the sources are heard (MuxNode.run): checked here, at start-up.
    check_topic(node, "output", cfg.output, suffix="thrust")  # (relative: MuxConfig, as the controller's)
    return cfg


class MuxNode(Node):
    # Per-source settings of sources not in ``sources`` are accepted unused (birotor_bringup's
    # birotor.yaml carries them for every controller it may launch); any other unknown
    # parameter is an error (birotor.ros_util.check_parameters).
    ACCEPTED_UNDECLARED = (r"[^./]+\.(topic|priority|timeout)",)

    def __init__(self) -> None:
        super().__init__("mux", namespace=DEFAULT_NAMESPACE)
        self.cfg = config_from_parameters(self)
        self.core = MuxCore(self.cfg, self._emit, self._on_switch, self._on_swap, on_report=self._on_report)
        self.status_name, self.hardware_id = status_identity(self, "mux")
        self._select_param = self.cfg.select  # what the select parameter says (kept equal to the core's)
        # The outputs are created once every source is matched (run()): the simulator starts only
        # when it sees a command publisher, so it never starts before the mux can hear the controllers.
        self.pub_tail: Any = None
        self.pub_thrust: Any = None
        self.pub_active = self.create_publisher(String, "mux/active", LATCHED)
        self.pub_diag = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, RECORDED)
        # Reports made before the outputs open (run()): sent when they open, once their readers are matched.
        self._held_reports: deque[DiagnosticArray] = deque(maxlen=HELD_REPORTS)
        self.subs: list[Any] = []
        for spec in self.cfg.sources:
            if self.cfg.tail:  # tail first: served before the thrust (the lockstep protocol)
                self.subs.append(self.create_subscription(
                    Float64, f"{spec.topic}/tail_torque", partial(self.core.on_tail, spec.name), RELIABLE, raw=True))
            self.subs.append(self.create_subscription(
                Float64MultiArray, f"{spec.topic}/thrust", partial(self.core.on_thrust, spec.name), RELIABLE,
                raw=True))
        select = self.create_subscription(String, "mux/select", self._on_select, RELIABLE)
        # The simulator's status says when its run is over (MuxCore.run_finished: from then on a
        # silent source is not a dead one). A few reports a second, decoded only when one says so.
        self._sim_status = status_identity(self, "sim")[0]
        diagnostics = self.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics, RELIABLE,
                                               raw=True)
        self.add_on_set_parameters_callback(self._on_parameters)
        self.sim_clock = SimClock(self)  # use_sim_time: the clock follows the newest answer's tag
        self.executor_ = LeanExecutor(self)
        # Low-rate topics off the loop's path: served every SERVICE_POLL_S (0.05 s), and before any
        # switch a timeout would make (run()), so a "finished" report is seen before it is judged.
        self.executor_.serve_slowly(select)
        self.executor_.serve_slowly(diagnostics)

    def _emit(self, tail: bytes | None, thrust: bytes) -> None:
        if tail is not None and self.pub_tail is not None:
            self.pub_tail.publish(tail)
        self.pub_thrust.publish(thrust)

    def _on_switch(self, old: str | None, new: str | None) -> None:
        self.pub_active.publish(String(data=new or ""))
        reason = self.core.last_reason
        self.get_logger().info(f"{reason}: active source: {old} -> {new}")
        ok = reason in ("selected", "recovered")
        self._publish_status(ok, f"{old} -> {new}: {reason}", {
            "active": new or "", "previous": old or "", "reason": reason, "switches": str(self.core.switches)})

    def _on_diagnostics(self, data: bytes) -> None:
        # The sim's value "state": "finished" or "paused", or "running" while a pause is on; most reports
        # are not read further.
        if b"finished" not in data and b"paused" not in data and not (
                self.core.paused_at is not None and b"running" in data):
            return
        try:
            msg = deserialize_message(data, DiagnosticArray)
        except Exception:  # not a report to act on (DDS hands well-formed CDR; best effort here)
            return
        for status in msg.status:
            if status.name != self._sim_status:
                continue
            state = next((kv.value for kv in status.values if kv.key == "state"), "")
            if state == "finished":
                self.core.run_finished(stamp_ns(msg.header.stamp))
            elif state == "paused":
                self.core.sim_paused(stamp_ns(msg.header.stamp))
            elif state == "running":
                self.core.sim_running(stamp_ns(msg.header.stamp))

    def _on_report(self) -> None:
        self._publish_status(*self.core.status())

    def _publish_status(self, ok: bool, message: str, values: dict[str, str]) -> None:
        status = DiagnosticStatus(
            level=DiagnosticStatus.OK if ok else DiagnosticStatus.WARN, name=self.status_name, message=message,
            hardware_id=self.hardware_id, values=[KeyValue(key=k, value=v) for k, v in values.items()])
        msg = DiagnosticArray(status=[status])
        tag = self.core.latest_tag or 0
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(tag, 1_000_000_000)
        if not self.core.open:
            self._held_reports.append(msg)
            return
        self.pub_diag.publish(msg)

    def _on_swap(self, tag: int, to: str) -> None:
        self.get_logger().info(f"scheduled swap at t={tag / 1e9:.3f} s to {to}")

    def _on_select(self, msg: String) -> None:
        problem = self.core.select(msg.data.strip())
        if problem:
            self.get_logger().warning(f"mux/select: {problem}")

    def _sync_select_parameter(self) -> None:
        """The select parameter follows a selection by topic, by the schedule or by a new run (set
        here in the loop, not while an answer is served: a parameter set costs ~100 us)."""
        if self.core.selected != self._select_param:
            self._select_param = self.core.selected
            self.set_parameters([Parameter("select", Parameter.Type.STRING, self.core.selected)])

    def _on_parameters(self, params: list[Any]) -> SetParametersResult:
        for p in params:
            if p.name == "select":
                value = p.value
                if not isinstance(value, str):  # dynamically typed (birotor.ros_util.param): refused here
                    return SetParametersResult(successful=False, reason=(
                        f"select must be a string (a source name, \"\" = by priority), got {p.type_.name} "
                        f"{value!r}"))
                problem = self.core.select(value)  # the switch is the loop's, as for mux/select
                if problem:
                    return SetParametersResult(successful=False, reason=problem)
                self._select_param = value
        return SetParametersResult(successful=True)  # the others are read-only (birotor.ros_util.param)

    def run(self) -> int:
        spin = self.executor_.spin_once
        if self.cfg.wait_for_sources:
            wait_while_missing(self, self.executor_,
                               lambda: [s.topic_name for s in self.subs if s.get_publisher_count() < 1],
                               "source publishers")
        out = self.cfg.output
        if self.cfg.tail:
            self.pub_tail = self.create_publisher(Float64, f"{out}/tail_torque", RECORDED)
        self.pub_thrust = self.create_publisher(Float64MultiArray, f"{out}/thrust", RECORDED)
        realtime_scheduling(self, self.cfg.realtime_priority)
        # Each output must have matched wait_for_subscribers readers (on the writer's side: a reader
        # that sees the mux is not yet one its samples reach); the answers that come meanwhile are
        # held (MuxCore), not forwarded into a sample no reader gets.
        need = self.cfg.wait_for_subscribers
        pubs = [p for p in (self.pub_tail, self.pub_thrust) if p is not None]
        # /diagnostics: the mux's own subscription is one of its writer's matched readers.
        diag_need = 2 if self.cfg.wait_for_recorder else 0
        wait_while_missing(self, self.executor_,
                           lambda: short_of_readers(pubs, need) + short_of_readers([self.pub_diag], diag_need),
                           f"{need} subscribers" + (" and a /diagnostics reader" if diag_need else ""))
        self.core.start()  # forwards an answer held meanwhile
        while self._held_reports:  # after the forward: it is on the loop's critical path, they are not
            self.pub_diag.publish(self._held_reports.popleft())
        sim_clock = self.sim_clock
        core = self.core
        while not Stop.requested:
            spin(0.01)
            if core.choose() != core.active:
                # A switch is due (a source went silent?): first serve what is still queued (a spin
                # takes one message per subscription), so that a stalled mux does not judge a source
                # dead whose answers are waiting; then switch (update judges again).
                while spin(0.0, everything=True):
                    pass
                core.update()  # a source that went silent falls back to the next
            self._sync_select_parameter()
            if core.latest_tag is not None:
                sim_clock.set(core.latest_tag)
        return 0

    def close(self) -> None:
        pass


def main(args: list[str] | None = None) -> int:
    """Entry point of the command mux (``birotor node mux``, ros_pkgs' executable)."""
    return node_main(MuxNode, args, "command mux")


if __name__ == "__main__":
    sys.exit(main())
