"""The simulator node: :class:`sim_node.lockstep.SimCore` on the ROS 2 graph (a thin adapter).

Topics (INTERFACES.md; names relative to the node namespace, default ``/birotor``):
publishes ``/clock``, ``state``, ``rotor_thrust``, ``odom`` once per step and ``/diagnostics``
(diagnostic_msgs/DiagnosticArray, every ``diagnostics_period`` of sim time, at once after a
step with a problem (at most every 0.1 s of sim time), at the end of a run, once a wall second
while a finished run waits for a reset (logged once), and in lockstep once a wait for the
recorder has lasted ``PAUSE_REPORT_S``: state
``paused``; status name ``<namespace>/sim``, hardware_id the namespace; level and
message from :meth:`sim_node.lockstep.SimCore.status`: how things stand now, the counters
keep the history); subscribes ``cmd/thrust`` and, with
tail, ``cmd/tail_torque``; serves ``reset`` (std_srvs/Trigger: back to the start state).

Modes: ``lockstep`` (experiments): publish state k, wait for the command that answers it
(the ``answers_ns`` tag, :mod:`sim_node.lockstep`), step; an answer missing after
``lockstep_timeout`` wall seconds is a *late step* (zero-order hold). ``realtime``: a
wall-clock loop at 1/dt stepping with the latest command, optionally SCHED_FIFO
(``realtime_priority``), reporting period jitter, missed steps and command latency.
The command checks, the hold and the motor cut are :class:`~sim_node.lockstep.SimCore`'s.
In lockstep the sim also listens to ``recorder/progress`` and waits while it is more than
``recorder_max_lag`` sim seconds ahead of the recorder (:class:`~sim_node.lockstep.RecorderPacer`),
and once the run is over until the recorder is within ``END_SLACK_STEPS`` steps of its end.

Start-up: a subscriber that matched the sim's publisher is not yet one the sim's state reaches
(discovery completes on both sides at different moments), so state 0 can be lost. Until state 0
is answered the sim therefore re-publishes it (the state message alone, every ``REPUBLISH_S``
wall seconds, for at most ``START_WAIT_S``; controllers and the recorder drop a repeated,
byte-identical state). The answer can be lost the same way, controller to mux or mux to sim: a
controller answers state 0 again when it is still re-published ``START_RETRY_S`` (1 s) after its
answer, and the mux forwards that retry (:mod:`controller_nodes.answering`). In lockstep this
waiting is not counted as late steps (a state 0 still unanswered after ``START_WAIT_S`` then
waits ``lockstep_timeout`` more and is a late step); in realtime the wall clock of the run
starts at the first accepted command (or after ``START_WAIT_S``, then flying the motor cut
until one comes).

The tail torque is served before the thrust when both are ready: :class:`LeanExecutor` serves
subscriptions in creation order and the tail subscription is created first (writers of one
participant reach a reader in the order they were sent), so a controller's pair stays together.
The state goes out first each step (what the controllers wait for); ``/clock``, ``rotor_thrust``,
``odom`` and diagnostics follow while they compute. All parameters map onto
:class:`~sim_node.lockstep.SimNodeConfig` in :func:`config_from_parameters`.

The graph's shared plumbing lives in :mod:`birotor.ros_util` (QoS, executor, parameters),
:mod:`sim_node.protocol` (the answer tag) and :mod:`sim_node.lockstep` (the core).
"""

from __future__ import annotations

import math
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.duration import Duration
from rclpy.node import Node
from std_msgs.msg import Float64, Float64MultiArray
from std_srvs.srv import Trigger

from birotor.ros_util import (
    COMMANDS,
    DEFAULT_NAMESPACE,
    DIAGNOSTICS_TOPIC,
    RECORDED,
    RELIABLE,
    LeanExecutor,
    SimClock,
    Stop,
    as_bool,
    as_float,
    as_floats,
    as_int,
    as_str,
    node_main,
    param,
    realtime_scheduling,
    status_identity,
    vehicle_from_parameters,
)
from sim_node import cdr
from sim_node import ros_messages as rm
from sim_node.lockstep import (
    RecorderPacer,
    SimCore,
    SimNodeConfig,
    StepMessages,
)
from sim_node.params import SimConfig
from sim_node.protocol import tag_from_label

REPUBLISH_S = 0.05  # wall s between re-publications of an unanswered state 0
START_WAIT_S = 10.0  # wall s the sim waits for state 0's answer before it goes ahead
IDLE_REPORT_S = 1.0  # wall s between /diagnostics reports of a finished run waiting for a reset (the usual 1 Hz)
# Lockstep: a wait for the recorder this long (wall s) is reported (state paused): well within the mux's
# 0.5 s source timeout in birotor fly, and the mux serves /diagnostics every 0.05 s and before any switch.
PAUSE_REPORT_S = 0.1
PROGRESS_LOG_S = 5.0  # wall s between the log's progress lines (birotor fly shows them)
END_SLACK_STEPS = 20  # lockstep: the recorder may be this many steps behind at the end (2x its report interval)


def config_from_parameters(node: Node) -> SimNodeConfig:
    """The one mapping of the sim node's ROS parameters onto :class:`SimNodeConfig`."""
    d = SimNodeConfig()
    vehicle = vehicle_from_parameters(node)
    sim = SimConfig(
        dt=param(node, "dt", d.sim.dt, as_float, "s, the control and physics step"),
        substeps=param(node, "substeps", d.sim.substeps, as_int, "pymunk sub-steps per control step"),
        iterations=param(node, "iterations", d.sim.iterations, as_int, "pymunk solver iterations"),
    )
    return SimNodeConfig(
        vehicle=vehicle,
        sim=sim,
        start=param(node, "start", list(d.start), as_floats,
                    "the start state: [p_x, p_y] in m, or the full state vector"),
        goal=param(node, "goal", list(d.goal), as_floats,  # type: ignore[arg-type]  # __post_init__ checks its length
                   "[g_x, g_y] in m, the goal (terminated 5 m away, Eq. 4.20)"),
        mode=param(node, "mode", d.mode, as_str,
                   "lockstep (wait for each step's answer) | realtime (a wall-clock loop at 1/dt)"),
        duration=param(node, "duration", d.duration, as_float, "sim seconds of the run; 0 = forever"),
        lockstep_timeout=param(node, "lockstep_timeout", d.lockstep_timeout, as_float,
                               "wall s to wait for a step's answer in lockstep (then: hold, late step)"),
        command_timeout=param(node, "command_timeout", d.command_timeout, as_float,
                              "sim seconds: a command older than this cuts the motors (ESC signal loss)"),
        wait_for_subscribers=param(node, "wait_for_subscribers", d.wait_for_subscribers, as_int,
                                   "state subscribers to wait for before step 0 (controllers + recorder)"),
        wait_for_recorder=param(node, "wait_for_recorder", d.wait_for_recorder, as_bool,
                                "also wait for readers of rotor_thrust, odom, /clock, /diagnostics"),
        settle_time=param(node, "settle_time", d.settle_time, as_float,
                          "wall seconds the graph must stay matched before the first step"),
        realtime_priority=param(node, "realtime_priority", d.realtime_priority, as_int,
                                "1..99: SCHED_FIFO for every thread (needs CAP_SYS_NICE); 0 = normal"),
        exit_when_done=param(node, "exit_when_done", d.exit_when_done, as_bool,
                             "exit once the run is over (duration reached, or the box left with stop_on_exit)"),
        stop_on_exit=param(node, "stop_on_exit", d.stop_on_exit, as_bool,
                           "end the run when the vehicle leaves the 10 m box (Eq. 4.20)"),
        diagnostics_period=param(node, "diagnostics_period", d.diagnostics_period, as_float,
                                 "sim seconds between /diagnostics reports"),
        recorder_max_lag=param(node, "recorder_max_lag", d.recorder_max_lag, as_float,
                               "lockstep: sim seconds the sim may run ahead of recorder/progress; 0 = never wait"),
    )


class SimNode(Node):
    def __init__(self) -> None:
        super().__init__("sim", namespace=DEFAULT_NAMESPACE)
        self.cfg = config_from_parameters(self)
        self.core = SimCore(self.cfg)
        self.vehicle = v = self.cfg.vehicle
        self.pub_state = self.create_publisher(rm.JointState, "state", RECORDED)
        self.pub_clock = self.create_publisher(rm.Clock, rm.CLOCK_TOPIC, RECORDED)
        self.pub_thrust = self.create_publisher(Float64MultiArray, "rotor_thrust", RECORDED)
        self.pub_odom = self.create_publisher(rm.Odometry, "odom", RECORDED)
        self.pub_diag = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, RECORDED)
        # Tail first: served before the thrust when both are ready (module doc).
        self.sub_tail = (
            self.create_subscription(Float64, "cmd/tail_torque", self._on_tail, COMMANDS, raw=True)
            if v.tail else None)
        # COMMANDS: deep enough that a flood cannot push the controller's answers out (ros_util)
        self.sub_thrust = self.create_subscription(Float64MultiArray, "cmd/thrust", self._on_thrust, COMMANDS,
                                                   raw=True)
        self.create_service(Trigger, "reset", self._on_reset)
        self.pacer = RecorderPacer(self.cfg.recorder_max_lag, expected=self.cfg.wait_for_recorder)
        if self.core.lockstep and self.cfg.recorder_max_lag > 0:
            self.create_subscription(rm.Clock, "recorder/progress", self._on_progress, RELIABLE, raw=True)
        self.executor_ = LeanExecutor(self)
        self.msgs = StepMessages(v)
        self._sim_clock = SimClock(self)
        self._last_progress = 0.0  # wall time of the last progress line (_log_progress)
        self._started = False  # run() has begun the run (a reset before that has nothing to restart)
        self.status_name, self.hardware_id = status_identity(self, "sim")

    def _on_tail(self, data: bytes) -> None:
        try:
            tau = cdr.float64_value(data)
        except ValueError as exc:
            self.core.reject_tail(str(exc))
            return
        if not math.isfinite(tau):
            self.core.reject_tail(f"tail torque is not finite: {tau}")
            return
        self.core.on_tail(tau)

    def _on_thrust(self, data: bytes) -> None:
        try:
            label, values = cdr.float64_array(data)
        except ValueError as exc:  # DDS delivers well-formed CDR; a damaged one is still only a rejection
            self.core.count.rejected_commands += 1
            self.core.problem(f"rejected thrust command: {exc}")
            return
        core = self.core
        untagged_before = core.untagged_answers
        core.on_thrust(tag_from_label(label), values)
        if core.untagged_answers and not untagged_before:  # the first untagged answer (lockstep)
            self.get_logger().warn(
                "untagged thrust commands: lockstep pairs each with the state current when it arrives, so a "
                "reply later than lockstep_timeout is taken for the next state's; commands queued before a "
                "state goes out are dropped as stale. Tag the answers (layout.dim[0].label = "
                "'answers_ns=<state stamp ns>') for a deterministic run")

    def _on_progress(self, data: bytes) -> None:
        try:
            self.pacer.on_progress(cdr.stamp_ns(data), time.perf_counter())
        except ValueError as exc:
            self.core.problem(f"ignored recorder/progress: {exc}")

    def _pace_recorder(self) -> None:
        """Lockstep: wait while the recorder is more than ``recorder_max_lag`` behind (RecorderPacer);
        a step that waits is counted."""
        if self.pacer.behind(self.core.now_ns, time.perf_counter()):
            self.pacer.waits += 1
            self._wait_for_recorder(report=True)

    def _wait_for_recorder(self, max_lag_ns: int | None = None, report: bool = False) -> None:
        """Spin while the recorder is more than ``max_lag_ns`` (default ``recorder_max_lag``) behind.
        ``report`` (a wait within the run): once it has lasted ``PAUSE_REPORT_S``, a ``/diagnostics``
        report says the run is ``paused``, so that the mux does not take its silent sources for dead
        ones (its source timeouts are wall time, controller_nodes.mux), and another one at its end
        says ``running`` again (a mux whose sources all died meanwhile hears no answer to end it)."""
        pacer, core = self.pacer, self.core
        began = time.perf_counter()
        while not Stop.requested and pacer.behind(core.now_ns, time.perf_counter(), max_lag_ns):
            if report and not core.paused and time.perf_counter() - began >= PAUSE_REPORT_S:
                core.paused = True
                self.publish_diagnostics()
            self.executor_.spin_once(0.05)
        if core.paused:  # the pause is over: said at once (the mux's pause ends with it, if no answer ends it first)
            core.paused = False
            self.publish_diagnostics()

    def _on_reset(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success = True
        if not self._started:
            # Still waiting for the graph: the run will begin at the start state anyway. Publishing
            # state 0 now would have it answered before the run, and the run's own (identical)
            # state 0 would then go unanswered as a repeat (controller_nodes.answering).
            response.message = f"not started yet: the run begins at start {self.cfg.start_state.tolist()}"
            return response
        self._restart()
        response.message = f"reset to start {self.cfg.start_state.tolist()}"
        return response

    # --- publishing ----------------------------------------------------------------------
    def _drop_queued_commands(self) -> None:
        """Lockstep, before a state goes out: take every thrust already queued, none of which can answer
        it (sent before it): counted stale (sim_node.lockstep's module doc). Off the loop's path for
        tagged answers: only before state 0, and before every state once untagged answers came."""
        take, n = self.sub_thrust.handle.take_message, 0
        while take(Float64MultiArray, True) is not None:
            n += 1
        if n:
            self.core.dropped_queued(n)

    def _publish_state(self) -> None:
        core = self.core
        if core.lockstep and (core.k == 0 or core.untagged_answers):
            self._drop_queued_commands()
        t, world = core.now_ns, core.world
        core.published(t, time.perf_counter())
        msgs = self.msgs
        self.pub_state.publish(msgs.state(t, world.state, world.last_forces))  # first: the controllers wait for it
        # The rest while they compute: deferring these until the answer is in measured worse (the
        # recorder then wakes once per message instead of once per burst: 14 against 7 wake-ups a step).
        self.pub_clock.publish(msgs.clock(t))
        self.pub_thrust.publish(msgs.rotor_thrust(world.rotor_thrust, t))  # tagged with its step
        self.pub_odom.publish(msgs.odom(t, world.state))
        self._sim_clock.set(t)  # use_sim_time: the sim's own clock is its step (birotor.ros_util.SimClock)

    def publish_diagnostics(self, final: bool = False) -> None:
        core = self.core
        values = core.report(final or core.done)
        level, message = core.status(final or core.done)  # a finished run's reports judge the whole run
        status = DiagnosticStatus(
            level=_LEVELS[level], name=self.status_name, message=message, hardware_id=self.hardware_id,
            values=[KeyValue(key=k, value=val) for k, val in values.items()],
        )
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = rm.time_msg(core.now_ns)
        self.pub_diag.publish(msg)
        core.problem_this_step = False

    # --- the run -------------------------------------------------------------------------
    def _restart(self) -> None:
        self.core.restart()
        self._publish_state()

    def _advance(self) -> None:
        self.core.step()
        self._publish_state()
        if self.core.diagnostics_due():
            self.publish_diagnostics()
            self._log_progress()

    def _log_progress(self) -> None:
        """Every ``PROGRESS_LOG_S`` wall seconds a log line says how far the run is (``birotor fly``
        shows it): checked at the periodic reports only (once a second of sim time)."""
        core, now = self.core, time.perf_counter()
        if core.wall_start is None or now - self._last_progress < PROGRESS_LOG_S or core.done:
            return
        self._last_progress = now
        total = f" of {self.cfg.duration:g} s" if self.cfg.steps is not None else ""
        rate = core.count.steps / (now - core.wall_start) if now > core.wall_start else 0.0
        self.get_logger().info(f"progress: sim time {core.now_ns / 1e9:.1f} s{total}, {rate:.0f} steps/s")

    def _graph_ready(self) -> bool:
        return not self._graph_missing()

    def _graph_missing(self) -> list[str]:
        """What the start waits for and is still missing, in words (for the start-up log too; off the loop's path)."""
        cfg = self.cfg
        missing = []
        have = self.pub_state.get_subscription_count()
        if have < cfg.wait_for_subscribers:
            missing.append(f"{have}/{cfg.wait_for_subscribers} state subscribers")
        for sub, what in ((self.sub_thrust, "thrust"), (self.sub_tail, "tail torque")):
            if sub is not None and sub.get_publisher_count() < 1:
                missing.append(f"a {what} command publisher on {sub.topic_name}")
        if cfg.wait_for_recorder:
            for pub in (self.pub_thrust, self.pub_odom, self.pub_clock, self.pub_diag):
                if pub.get_subscription_count() < 1:
                    missing.append(f"a subscriber of {pub.topic_name} (wait_for_recorder)")
        return missing

    def _wait_for_graph(self) -> bool:
        if self.cfg.wait_for_subscribers == 0 and not self.cfg.wait_for_recorder:
            return True
        last_log = time.monotonic()
        ready_since: float | None = None
        while not Stop.requested:
            ready_since = (ready_since or time.monotonic()) if self._graph_ready() else None
            if ready_since is not None and time.monotonic() - ready_since >= self.cfg.settle_time:
                return True
            self.executor_.spin_once(0.02)
            if time.monotonic() - last_log > 5.0:
                last_log = time.monotonic()
                missing = self._graph_missing()
                self.get_logger().info("waiting for the graph: " + (
                    "; ".join(missing) if missing else f"all matched, settling for {self.cfg.settle_time} s"))
        return False

    def _lockstep_wait(self) -> None:
        core = self.core
        if core.k == 0 and not core.answered:
            if self._await_start():
                return
        spin = self.executor_.spin_once
        deadline = time.perf_counter() + self.cfg.lockstep_timeout
        while not core.answered and not Stop.requested:
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                core.late()
                return
            spin(min(remaining, 0.1))

    def _await_start(self) -> bool:
        """Re-publish state 0 until a command is accepted (module doc); False after START_WAIT_S."""
        core, spin = self.core, self.executor_.spin_once
        started = time.perf_counter()
        next_pub = started + REPUBLISH_S
        while not Stop.requested:
            if core.commanded:
                return True
            now = time.perf_counter()
            if now - started >= START_WAIT_S:
                return False
            if now >= next_pub:
                self.pub_state.publish(self.msgs.state(0, core.world.state, core.world.last_forces))
                next_pub = now + REPUBLISH_S
            spin(max(0.0, min(next_pub - now, 0.02)))
        return True

    def run(self) -> int:
        if not self._wait_for_graph():
            return 0
        realtime_scheduling(self, self.cfg.realtime_priority)  # every thread (birotor.ros_util)
        core, cfg = self.core, self.cfg
        self.get_logger().info(f"running {cfg.mode}, {'forever' if cfg.steps is None else f'{cfg.steps} steps'}, "
                               f"from {cfg.start_state.tolist()}")
        self._started = True
        self._restart()
        self.publish_diagnostics()
        if not core.lockstep:
            waited = time.perf_counter()
            self._await_start()  # the run's wall clock starts with the first accepted command
            waited = time.perf_counter() - waited
            self.get_logger().info(f"first command after {waited:.3f} s: the realtime clock starts"
                                   if core.commanded else
                                   f"no command after {waited:.3f} s: the realtime clock starts on cut motors")
        core.wall_start = time.perf_counter()
        self._last_progress = core.wall_start
        self.pacer.start(core.wall_start)
        period = cfg.sim.dt
        next_tick = time.perf_counter() + period
        idle_report = 0.0
        waiting_said = False
        while not Stop.requested:
            if core.done:
                if cfg.exit_when_done:
                    break
                if not waiting_said:  # (said once a run: with exit_when_done false nothing else shows it)
                    waiting_said = True
                    self.get_logger().info(f"run finished at sim time {core.now_ns / 1e9:g} s ({core.k} steps"
                                           f"{', left the box' if core.terminated else ''}): waiting for a reset "
                                           "(std_srvs/Trigger on reset)")
                self.executor_.spin_once(0.1)  # idle: a reset service call restarts
                if not core.done:
                    self.get_logger().info("reset: a new run from the start state")
                    waiting_said = False
                    core.wall_start = time.perf_counter()
                    next_tick = core.wall_start + period
                elif time.monotonic() - idle_report >= IDLE_REPORT_S:  # still there: not stale to a monitor
                    idle_report = time.monotonic()
                    self.publish_diagnostics()
                continue
            if core.lockstep:
                self._lockstep_wait()
                self._pace_recorder()
                if not Stop.requested:
                    self._advance()
                continue
            remaining = next_tick - time.perf_counter()
            if remaining > 0:
                self.executor_.spin_once(min(remaining, 0.1))
                continue
            core.tick(time.perf_counter(), next_tick)
            self._advance()
            next_tick += period
        if core.wall_end is None:
            core.wall_end = time.perf_counter()
        if core.lockstep and not Stop.requested:
            # The run is over: let the recorder (it may lag at low priority, runlog.recorder_node)
            # catch up to the last END_SLACK_STEPS steps, so that its drain at shutdown has little
            # left to serve; bounded like every pacer wait (a silent recorder is not waited for).
            self._wait_for_recorder(END_SLACK_STEPS * cfg.step_ns)
        self.publish_diagnostics(final=True)
        r = core.report(final=True)
        self.get_logger().info(
            f"{r['state']}: {r['steps']} steps, {r['steps_per_second']} steps/s, {r['late_steps']} late, "
            f"{r['rejected_commands']} rejected, {r['clamped_commands']} clamped, {r['motor_cut_steps']} motor cuts, "
            f"{self.pacer.waits} waits for the recorder")
        return 0

    def close(self) -> None:
        # The run's last messages must reach the recorder before this process goes away.
        for pub in (self.pub_clock, self.pub_state, self.pub_thrust, self.pub_odom, self.pub_diag):
            try:
                pub.wait_for_all_acked(Duration(seconds=2))
            except Exception:  # best effort at shutdown
                pass


_LEVELS = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR)


def main(args: list[str] | None = None) -> int:
    """Entry point of the sim node (``birotor node sim``, ros_pkgs' executable)."""
    return node_main(SimNode, args, "sim node")


if __name__ == "__main__":
    sys.exit(main())
