"""The simulator node's loop logic, without rclpy: lockstep pairing, zero-order hold, command
checks, the command timeout (motor cut), counters and the diagnostics values.

:class:`SimCore` is driven by :class:`sim_node.node.SimNode` (messages <-> numpy, the wait,
publishing) and by the tests directly (``tests/test_sim_core.py``): the same object, no graph.

Which command answers state k (lockstep protocol)
-------------------------------------------------
Float64MultiArray has no header, so the answer carries the stamp of the state it answers in
its layout: ``layout.dim[0]`` is the array's one dimension (size 2, stride 2) and its
``label`` reads ``answers_ns=<state header.stamp in ns>`` (:mod:`sim_node.protocol`'s
``tag_thrust``, ``thrust_tag``, ``thrust_tag_raw`` for the serialized message). The sim steps when
the thrust tagged with the current state's stamp arrives; a reply with an older tag (a late
one, or a second one after a mux swap) is *stale*: counted and ignored, so a late reply can
never shift the pairing. A thrust without a tag (a third-party controller) answers whatever
state is current when it arrives; so that an early, extra or burst one cannot stay queued and shift
the pairing for the rest of the run, the node drops every command already queued when a state goes
out (it was sent before that state, so it answers none), before state 0 always and before every state
once untagged answers came (:attr:`SimCore.untagged_answers`), counted as stale. What stays beyond
any fix without the tag: an untagged reply later than the lockstep timeout, or an extra one still
in flight when the next state goes out, is taken as that state's answer, and the run goes on one
step behind (tag the answers for a deterministic run). In realtime mode any answer newer than the
held one is taken (zero-order hold by tag), except one tagged later than the current state (an
answer from before a reset). A command before the run (the node's wait for its graph) answers no
state: counted stale. The tail torque (std_msgs/Float64, no room for a tag) is
published *before* the thrust, and the latest one is applied with the tagged thrust.

Command checks: a non-finite or wrong-length command is rejected (it never reaches the world;
in lockstep a rejected *answer* still ends the wait, with the held command), a finite
out-of-range one is clamped to [0, f_max] / [-tau_max, tau_max]; both are counted and
reported. A command older than ``command_timeout`` (sim seconds) cuts the motors (ESC signal
loss: zero thrust, zero tail torque), counted per step.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller_nodes.base import error_state
from sim_node import cdr, frames
from sim_node.params import MAX_DURATION_S, SimConfig, VehicleParams, control_steps
from sim_node.protocol import check_realtime_priority
from sim_node.task import BOX_HALF_WIDTH, out_of_box
from sim_node.world import World

GOAL_LIMIT_M = 1e6  # |g_x|, |g_y| at most: float64 resolves 1e-10 m there (check_start_in_box)


def check_start_in_box(start: Any, goal: Any) -> None:
    """A start the run does not end at once: within the box around the goal where the simulator's
    own termination test (thesis Eq. 4.20, :func:`sim_node.task.out_of_box`; ``stop_on_exit``)
    keeps flying. ``start``: [p_x, p_y, ...], ``goal``: [g_x, g_y]. The one check and message of
    the sim node (:class:`SimNodeConfig`), the launch files and ``birotor fly``/``rollout``. A goal
    farther than ``GOAL_LIMIT_M`` from the origin is refused too: the world is in absolute coordinates,
    where float64 no longer resolves the motion (at 1e15 m, steps of 0.125 m: a student's 2 m step
    there never settled, and at 1e17 m the start and the goal were one point)."""
    if not max(abs(float(goal[0])), abs(float(goal[1]))) <= GOAL_LIMIT_M:
        raise ValueError(f"the goal ({goal[0]:g}, {goal[1]:g}) is farther than {GOAL_LIMIT_M:g} m from the origin: "
                         "the simulator works in absolute coordinates, where float64 cannot resolve the vehicle's "
                         "motion that far out; fly the same step around a goal nearer the origin")
    if out_of_box(np.subtract(start[:2], goal[:2])):
        raise ValueError(
            f"the start ({start[0]:g}, {start[1]:g}) is outside the box of +-{BOX_HALF_WIDTH:g} m in x and in y "
            f"around the goal ({goal[0]:g}, {goal[1]:g}), where a run ends at once (thesis Eq. 4.20)")


class SampleRing:
    """The last ``capacity`` float samples in one preallocated float64 array (8 B a sample, all
    of it written once at construction, so resident: the memory the sim's statistics take is flat
    from the first step, where a ``deque`` of Python floats grew by ~32 B a sample for the first
    17 minutes at 100 Hz)."""

    def __init__(self, capacity: int) -> None:
        self._buf = np.full(capacity, np.nan)  # full, not empty: touch every page now
        self._n = 0  # samples ever appended

    def append(self, value: float) -> None:
        self._buf[self._n % len(self._buf)] = value
        self._n += 1

    def __len__(self) -> int:
        return min(self._n, len(self._buf))

    def __getitem__(self, i: int) -> float:
        """The i-th oldest sample still held."""
        if not 0 <= i < len(self):
            raise IndexError(i)
        start = self._n - len(self)
        return float(self._buf[(start + i) % len(self._buf)])

    def last(self, n: int) -> np.ndarray:
        """The newest ``n`` samples (fewer if fewer were appended), in any order."""
        k = min(n, len(self))
        idx = (self._n - 1 - np.arange(k)) % len(self._buf)
        return self._buf[idx]

    def values(self) -> np.ndarray:
        """Every sample held, in any order."""
        return self._buf[: len(self)]


def percentile_ms(samples: Any, q: float) -> float:
    return float(np.percentile(np.asarray(samples), q) * 1e3) if len(samples) else float("nan")


def rss_mb(pid: int | None = None) -> float:
    """Resident memory (VmRSS) of a process (default: this one), MB; NaN if it is gone (Linux /proc)."""
    try:
        with open(f"/proc/{os.getpid() if pid is None else pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


# --- configuration --------------------------------------------------------------------------
MODES = ("lockstep", "realtime")
_PROBLEM_NAMES = ("rejected commands", "late steps", "motor-cut steps", "missed steps", "clamped commands")
PROBLEM_REPORT_GAP_NS = 100_000_000  # sim ns: problem reports at most this often (SimCore.diagnostics_due)


@dataclass(frozen=True)
class SimNodeConfig:
    """Everything the simulator node is told (ROS parameters, :func:`sim_node.node.config_from_parameters`).

    ``start``: the full state (2 values = p_x, p_y with the rest zero). ``duration`` in sim
    seconds, 0 = forever. ``lockstep_timeout`` wall seconds; ``command_timeout`` and
    ``diagnostics_period`` sim seconds. ``wait_for_subscribers``: state subscribers (controllers
    + recorder) that must be matched, with a command publisher, before the first step (0: start
    at once); ``wait_for_recorder`` also waits for subscribers of rotor_thrust, odom, /clock and
    /diagnostics; ``settle_time`` (wall s) the graph must stay ready before the first step (a reader
    sees its writer a moment before the writer sees the reader: until then nothing reaches it).
    ``realtime_priority`` > 0: run every thread of the sim SCHED_FIFO at that priority (needs
    CAP_SYS_NICE; without it a warning and normal scheduling) for a steadier realtime period
    (:func:`birotor.ros_util.realtime_scheduling`; the controller and the mux take it too).
    ``stop_on_exit``: end the run when it leaves the 10 m box (4.20), as
    :func:`controller_nodes.runner.run` does; with it a start outside the box is refused
    (:func:`check_start_in_box`: the run would end at its first step). ``recorder_max_lag`` (sim s,
    0 = off): in lockstep, how far the sim may run ahead of the recorder's ``recorder/progress``
    (:class:`RecorderPacer`).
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
    # 1 s: diagnostic_updater's default rate. A report (percentiles, /proc, a DiagnosticArray
    # built and serialized by rclpy) takes ~0.7 ms of the sim's CPU; every 0.1 s it cost the
    # lockstep loop one such stall every 10 steps.
    diagnostics_period: float = 1.0
    recorder_max_lag: float = 2.0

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
        if self.stop_on_exit:
            check_start_in_box(self.start, self.goal)
        for name in ("duration", "lockstep_timeout", "command_timeout", "diagnostics_period"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0 or (v == 0 and name != "duration"):
                raise ValueError(f"{name} must be a {'non-negative' if name == 'duration' else 'positive'} "
                                 f"finite number of seconds, got {v!r}")
        if self.duration > MAX_DURATION_S:
            raise ValueError(f"duration must be at most {MAX_DURATION_S:g} s (sim time in int64 nanoseconds; 0 runs "
                             f"forever), got {self.duration!r}")
        for name in ("settle_time", "recorder_max_lag"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0 s, got {v!r}")
        check_realtime_priority(self.realtime_priority)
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
        return control_steps(self.duration, self.sim.dt) if self.duration > 0 else None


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


class RecorderPacer:
    """Lockstep back-pressure from the recorder: the sim does not run more than ``max_lag_ns`` of
    sim time ahead of what the recorder has written (its ``recorder/progress`` stamps).

    Without it a recorder that gets less CPU than the loop (a loaded machine: the loop's three
    processes against the recorder's one) falls behind until the DDS queues (``RECORDED`` /
    ``RECORDING`` depth, 1000 / 2000 messages) overflow and drop messages. With ``expected``
    (the sim's ``wait_for_recorder``) the pacer counts from sim time 0 at :meth:`start`;
    otherwise it is off until the first progress report (a graph without a recorder never
    waits). A recorder that reports nothing for ``stall_s`` wall seconds is taken as gone (or
    one that does not report, e.g. ``ros2 bag record``) and no longer waited for.
    """

    def __init__(self, max_lag_s: float, stall_s: float = 2.0, expected: bool = False) -> None:
        self.max_lag_ns = int(max_lag_s * 1e9)
        self.stall_s = stall_s
        self.expected = expected
        self.progress_ns: int | None = None
        self.progress_wall = 0.0
        self.waits = 0  # steps that waited for the recorder

    def start(self, wall: float) -> None:
        """The run starts (first step): an expected recorder is at sim time 0 as of now."""
        if self.expected and self.progress_ns is None:
            self.progress_ns, self.progress_wall = 0, wall

    def on_progress(self, t_ns: int, wall: float) -> None:
        self.progress_ns = t_ns
        self.progress_wall = wall

    def behind(self, now_ns: int, wall: float, max_lag_ns: int | None = None) -> bool:
        """True while the sim at ``now_ns`` must wait for the recorder (more than ``max_lag_ns``,
        default the configured lag, behind it and not stalled)."""
        if self.max_lag_ns <= 0 or self.progress_ns is None:
            return False
        lag = self.max_lag_ns if max_lag_ns is None else max_lag_ns
        return now_ns - self.progress_ns > lag and wall - self.progress_wall < self.stall_s


class StepMessages:
    """The serialized messages of one step (INTERFACES.md; the same bytes as
    :mod:`sim_node.ros_messages` builds, packed by :mod:`sim_node.cdr` at a fraction of the cost)."""

    def __init__(self, vehicle: VehicleParams) -> None:
        from sim_node import ros_messages as rm

        self._q, self._v = ([0, 1, 2, 6], [3, 4, 5, 7]) if vehicle.tail else ([0, 1, 2], [3, 4, 5])
        self._state = cdr.JointStateEncoder(vehicle.coordinate_names, rm.WORLD_FRAME)
        self._odom = cdr.OdometryEncoder(rm.WORLD_FRAME, rm.BODY_FRAME)

    def state(self, t_ns: int, x: np.ndarray, forces: np.ndarray) -> bytes:
        """sensor_msgs/JointState: position = q, velocity = q_dot, effort = generalized forces (4.12)."""
        return self._state.encode(t_ns, x[self._q].tolist(), x[self._v].tolist(), forces.tolist())

    def odom(self, t_ns: int, x: np.ndarray) -> bytes:
        """nav_msgs/Odometry world -> base_link, twist in the body frame (REP 103/105, SPEC.md 6)."""
        px, py, theta, vx, vy, omega = x[:6].tolist()
        pose = [*frames.planar_to_position(px, py).tolist(), *frames.theta_to_quaternion(theta).tolist()]
        twist = [*frames.world_to_body_velocity(theta, vx, vy).tolist(), *frames.angular_velocity_to_3d(omega).tolist()]
        return self._odom.encode(t_ns, pose, twist)

    @staticmethod
    def clock(t_ns: int) -> bytes:
        return cdr.clock(t_ns)

    @staticmethod
    def rotor_thrust(thrust: np.ndarray, t_ns: int | None = None) -> bytes:
        return cdr.float64_array2(float(thrust[0]), float(thrust[1]), t_ns)


# --- the loop logic -------------------------------------------------------------------------
class SimCore:
    """The world, the held command and the bookkeeping of one simulator (module doc).

    Use: :meth:`restart` (state 0 is then awaited), for every command message
    :meth:`on_tail` / :meth:`on_thrust`, :meth:`step` once the answer is in (lockstep,
    :attr:`answered`) or at a tick (realtime, after :meth:`tick`); :meth:`late` when the
    lockstep wait gives up. Wall times are ``time.perf_counter`` seconds.
    """

    def __init__(self, cfg: SimNodeConfig) -> None:
        self.cfg = cfg
        self.vehicle = v = cfg.vehicle
        self.world = World(v, cfg.sim)
        self.count = SimCounters()
        self.lockstep = cfg.mode == "lockstep"
        self._f_max = v.f_max
        self._tau_max = v.tail_torque_max if v.tail else 0.0
        self._step_ns = cfg.step_ns
        self._timeout_ns = cfg.command_timeout * 1e9
        self._diag_period_ns = int(cfg.diagnostics_period * 1e9)
        self.held = np.zeros(v.command_dim)  # zero-order hold
        self.thrust_time_ns: int | None = None  # when the held thrust was accepted (sim ns)
        self.tail_time_ns: int | None = None
        self.k = 0
        self.awaiting: int | None = None  # lockstep: stamp of the state waiting for its answer
        self.held_tag: int | None = None  # tag of the last accepted answer
        self.answered = False
        self.untagged_answers = False  # lockstep: a thrust without the tag came (module doc)
        self.done = False
        self.terminated = False
        self.paused = False  # lockstep: held back by the recorder (RecorderPacer) past PAUSE_REPORT_S
        self.problem_this_step = False
        self._reported_counts = (0, 0, 0, 0, 0)  # the problem counters at the previous report (status)
        self._run_counts = (0, 0, 0, 0, 0)  # ... at the start of the run (a reset's; start-up's for the first)
        self._restarted = False
        self._next_diag_ns = 0
        self._next_problem_ns = 0  # a problem is reported at once from this sim time on (diagnostics_due)
        self._pub_wall: dict[int, float] = {}
        self.latency = SampleRing(100_000)  # the last ~17 min at 100 Hz
        self.jitter = SampleRing(100_000)
        # numpy's first percentile takes ~20 ms (lazy set-up, mostly importing numpy.ma), later ones
        # ~0.3 ms: it came with the first report that had samples, in a realtime run's first step,
        # whose next tick then came 10-12 ms late (the missed step of about every other 60 s
        # realtime benchmark).
        percentile_ms([0.0], 50)
        self.wall_start: float | None = None
        self.wall_end: float | None = None
        self._last_tick: float | None = None

    @property
    def now_ns(self) -> int:
        return self.k * self._step_ns

    @property
    def state(self) -> np.ndarray:
        return self.world.state

    def problem(self, text: str) -> None:
        self.count.last_problem = text
        self.problem_this_step = True

    # --- commands ------------------------------------------------------------------------
    def reject_tail(self, reason: str) -> None:
        self.count.rejected_commands += 1
        self.problem(f"rejected tail torque: {reason}")

    def on_tail(self, tau: float) -> None:
        """A finite tail torque, N m (clamped to +-tau_max); held from now on."""
        lim = self._tau_max
        if not -lim <= tau <= lim:
            self.count.clamped_commands += 1
            self.problem(f"clamped tail torque {tau:g} to +-{lim:g} N m")
            tau = min(max(tau, -lim), lim)
        self.held[2] = tau
        self.tail_time_ns = self.now_ns

    def on_thrust(self, tag: int | None, data: Any, wall: float | None = None) -> None:
        """A thrust message's tag and values (anything array-like). ``wall``: when it arrived
        (perf_counter s, for the command latency; default now)."""
        if not self._restarted:  # before the run (the node's wait for its graph): it answers no state
            self.count.stale_replies += 1
            return
        if tag is None:
            if self.lockstep:
                self.untagged_answers = True
        else:
            # lockstep: only the answer to the current state; realtime: any answer newer than the held
            # one, but none from the future: after a reset an answer to a state of the previous run can
            # still be in flight, and taking it as the newest would make every answer of the new run stale.
            if self.lockstep:
                fresh = tag == self.awaiting
            else:
                fresh = tag <= self.now_ns and (self.held_tag is None or tag > self.held_tag)
            if not fresh:
                self.count.stale_replies += 1
                return
            self.held_tag = tag
            sent = self._pub_wall.pop(tag, None)
            if sent is not None:
                self.latency.append((time.perf_counter() if wall is None else wall) - sent)
        # The usual case without numpy (the decoded message's tuple of two floats): this runs once
        # a step between the answer's arrival and the next state, on the loop's critical path.
        if type(data) is tuple and len(data) == 2 and type(data[0]) is float and type(data[1]) is float:
            values: Any = data
        else:
            values = np.asarray(data, dtype=float).reshape(-1)
        if len(values) != 2 or not all(map(math.isfinite, values)):
            self.count.rejected_commands += 1
            why = (f"thrust message must hold 2 values [f_l, f_r], got {len(values)}" if len(values) != 2
                   else f"thrust message has a non-finite value: {list(map(float, values))}")
            self.problem(f"rejected thrust command: {why}")
            if self.lockstep and tag is not None:
                self.answered = True  # the answer came, unusable: hold the last command
            return
        f_l, f_r = float(values[0]), float(values[1])
        fm = self._f_max
        c_l, c_r = min(max(f_l, 0.0), fm), min(max(f_r, 0.0), fm)
        if c_l != f_l or c_r != f_r:
            self.count.clamped_commands += 1
            self.problem(f"clamped thrust {[f_l, f_r]} to [0, {fm:g}] N")
        held = self.held
        held[0] = c_l
        held[1] = c_r
        self.thrust_time_ns = self.now_ns
        if self.lockstep:
            self.answered = True

    def command(self) -> np.ndarray:
        """The command for this step: the held one, or motors cut if it is too old (ESC signal loss)."""
        now = self.now_ns
        limit = self._timeout_ns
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

    # --- the run -------------------------------------------------------------------------
    def restart(self) -> None:
        """Back to the start state at t = 0 (awaiting its answer); counters other than steps stay."""
        self.world.reset(self.cfg.start_state)
        self.k = 0
        self.count.steps = 0
        self.done = False
        self.terminated = False
        self.thrust_time_ns = self.tail_time_ns = None
        self.held_tag = None
        self._pub_wall.clear()  # the new run's stamps start again at 0
        self.held[:] = 0.0
        self._next_diag_ns = 0
        self._next_problem_ns = 0
        self.awaiting = 0
        self.answered = False
        self._last_tick = None
        if self._restarted:  # a reset: the new run's final report judges the new run (status)
            self._run_counts = self._problem_counts()
            if self.wall_start is not None:  # its steps/s counts from here, as its steps do
                self.wall_start, self.wall_end = time.perf_counter(), None
        self._restarted = True

    def dropped_queued(self, n: int) -> None:
        """``n`` commands were queued when a state went out (lockstep; module doc): stale."""
        self.count.stale_replies += n

    def step(self) -> None:
        """One control step with the command of this step; the new state then awaits its answer."""
        state = self.world.step(self.command())
        self.k += 1
        self.count.steps = self.k
        if self.cfg.stop_on_exit and out_of_box(error_state(state, self.cfg.goal)):
            self.terminated = True
            self.done = True
        steps = self.cfg.steps
        if steps is not None and self.k >= steps:
            self.done = True
        if self.done:
            self.wall_end = time.perf_counter()
        self.awaiting = self.now_ns
        self.answered = False

    @property
    def commanded(self) -> bool:
        """A command came for the current state (lockstep) or is held (realtime): the start-up wait
        for state 0's answer is over (sim_node.node)."""
        return self.answered or self.thrust_time_ns is not None

    def published(self, t_ns: int, wall: float) -> None:
        """The state stamped ``t_ns`` went out at ``wall``: its answer's latency is measured from here."""
        pub = self._pub_wall
        pub[t_ns] = wall
        if len(pub) > 64:
            pub.pop(next(iter(pub)))

    def diagnostics_due(self) -> bool:
        """True (once) when a report is due: the run ended, the period elapsed, or a problem since the last
        report, at most once every ``PROBLEM_REPORT_GAP_NS`` of sim time: a run of problem steps (a stall
        of late, missed or motor-cut steps, a burst of bad commands) is reported at its first step and
        then every 0.1 s, not at every step (a report costs the sim ~0.7 ms, while it is behind already;
        the counters carry every step's)."""
        now = self.now_ns
        problem = self.problem_this_step and now >= self._next_problem_ns
        if self.done or now >= self._next_diag_ns or problem:
            self._next_diag_ns = now + self._diag_period_ns
            if problem:  # (a periodic report does not delay the next problem's)
                self._next_problem_ns = now + PROBLEM_REPORT_GAP_NS
            return True
        return False

    def late(self) -> None:
        """The lockstep wait gave up: the step goes ahead with the held command."""
        self.count.late_steps += 1
        self.problem(f"late step {self.k}: no answer within {self.cfg.lockstep_timeout:g} s")

    def tick(self, now: float, due: float) -> None:
        """Realtime: a tick at wall ``now`` for the one due at ``due`` (jitter; missed if > 1 period late)."""
        period = self.cfg.sim.dt
        if self._last_tick is not None:
            self.jitter.append(abs((now - self._last_tick) - period))
        if now - due > period:
            self.count.missed_steps += 1
            self.problem(f"missed step {self.k}: its tick came {1e3 * (now - due):.1f} ms late")
        self._last_tick = now

    def _problem_counts(self) -> tuple[int, int, int, int, int]:
        """The counters :meth:`status` reports on, in the order of ``_PROBLEM_NAMES`` (clamps last)."""
        c = self.count
        return c.rejected_commands, c.late_steps, c.motor_cut_steps, c.missed_steps, c.clamped_commands

    @property
    def run_state(self) -> str:
        """``waiting`` (for the graph, before the run), ``running``, ``paused`` (lockstep, held back by
        the recorder: the sources' silence is no sign of their death, controller_nodes.mux), ``finished``."""
        if self.done:
            return "finished"
        if self.wall_start is None:
            return "waiting"
        return "paused" if self.paused else "running"

    def status(self, final: bool = False) -> tuple[int, str]:
        """Level (0 OK, 1 WARN, 2 ERROR, as diagnostic_msgs/DiagnosticStatus) and message of a report.

        diagnostic_msgs conventions: the level says how things stand *now*, the counters keep the
        history. ERROR once the vehicle left the box (Eq. 4.20); WARN if a command was rejected or
        a step was late, missed or flown with the motors cut since the previous report (``final``,
        the reports of a finished run: in the run, since its start or its reset, where the counters
        keep everything since start-up); OK otherwise, with the run's state as the message, and any
        clamped command (the controller asked for more than the actuators give: saturation, not a
        fault) named in it."""
        counts = self._problem_counts()
        since = self._run_counts if final else self._reported_counts
        self._reported_counts = counts
        if self.terminated:
            return 2, f"left the box (+-5 m, Eq. 4.20) at t = {self.now_ns / 1e9:g} s"
        deltas = [a - b for a, b in zip(counts, since, strict=True)]
        news = [f"{n} {what}" for n, what in zip(deltas, _PROBLEM_NAMES, strict=True) if n > 0]
        when = " in this run" if final else " since the last report"
        last = f"; last: {self.count.last_problem}" if self.count.last_problem else ""
        if any(deltas[:-1]):  # a fault (the last counter, clamped commands, is saturation)
            return 1, ", ".join(news) + when + last
        if news:  # clamped only
            return 0, f"{self.run_state}; {news[0]}{when}{last}"
        return 0, self.run_state

    def report(self, final: bool = False) -> dict[str, str]:
        """The diagnostics values; the percentiles are over the whole run when ``final``, else over
        the last 1000 samples (cheap enough for every periodic report)."""
        c = self.count
        if final:
            lat, jit = self.latency.values(), self.jitter.values()
        else:
            lat, jit = self.latency.last(1000), self.jitter.last(1000)
        wall = (self.wall_end or time.perf_counter()) - self.wall_start if self.wall_start is not None else 0.0
        return {
            "mode": self.cfg.mode,
            "state": self.run_state,
            "steps": str(c.steps),
            "sim_time": f"{self.now_ns / 1e9:.6f}",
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
