"""The command mux's selection and forwarding, without rclpy (:mod:`controller_nodes.mux` is
the ROS adapter; the conventions are in its module doc).

:class:`MuxCore` keeps each source's latest answer (serialized: forwarded as it came), decides
the active source (the selected one if alive, else the alive source of highest priority; alive
= its last thrust younger than its wall-clock timeout, or holding an answer to a state newer than
the last forwarded, :meth:`MuxCore.alive`) and forwards through ``emit(tail,
thrust)``; ``on_switch(old, new)`` hears every change of the active source (after the forward), whose reason
(:meth:`MuxCore.switch_reason`: ``selected``, ``timeout fallback``, ``recovered``, ``no source
alive``) is then in :attr:`MuxCore.last_reason`; ``on_report()`` is called once a second of sim
time (by the answers' tags). A timeout is judged only by :meth:`MuxCore.update` called on its own
(the node drains its queues first when a switch is due), never while a message is served, nor
while the simulator says its run is finished or paused. An answer whose
tag was already forwarded is dropped, except a source's repeated answer to state 0 while that is
the newest forwarded (the controllers' start-up retry: the first may have been lost); a tag-0
answer starts a new run (forwarded-tag memory, selection and schedule start again; every source
is alive for one timeout from then).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from sim_node.protocol import check_output_prefix, check_realtime_priority, check_subscriber_count, thrust_tag_raw

REPORT_PERIOD_NS = 1_000_000_000  # the mux's periodic /diagnostics report, sim time


@dataclass(frozen=True)
class MuxSource:
    name: str
    topic: str
    priority: int
    timeout: float  # wall seconds

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name or "." in self.name:
            raise ValueError(f"source name must be a plain name, got {self.name!r}")
        if not self.topic or self.topic.endswith("/"):
            raise ValueError(f"source {self.name}: topic must be a topic prefix, got {self.topic!r}")
        if not self.timeout > 0:
            raise ValueError(f"source {self.name}: timeout must be > 0 s, got {self.timeout!r}")


@dataclass(frozen=True)
class MuxConfig:
    sources: tuple[MuxSource, ...]
    tail: bool = False
    select: str = ""
    swap_at: float = -1.0  # sim seconds; < 0: no scheduled swap
    swap_to: str = ""
    output: str = "cmd"
    wait_for_sources: bool = True
    wait_for_subscribers: int = 0  # readers each output must have matched before the first forward
    wait_for_recorder: bool = False  # /diagnostics must also have matched a reader besides the mux's own
    realtime_priority: int = 0  # SCHED_FIFO priority of every thread of the node (0: normal)

    def __post_init__(self) -> None:
        check_realtime_priority(self.realtime_priority)
        check_subscriber_count(self.wait_for_subscribers)
        check_output_prefix(self.output)
        names = [s.name for s in self.sources]
        if not names:
            raise ValueError("the mux needs at least one source (parameter sources)")
        if len(set(names)) != len(names):
            raise ValueError(f"source names must be unique, got {names}")
        if self.select and self.select not in names:
            raise ValueError(f"select {self.select!r} is not a source; sources: {names}")
        if self.swap_at >= 0 and self.swap_to not in names:
            raise ValueError(f"swap_to {self.swap_to!r} is not a source; sources: {names}")

    def by_priority(self) -> list[str]:
        order = sorted(enumerate(self.sources), key=lambda item: (-item[1].priority, item[0]))
        return [s.name for _, s in order]


class _Source:
    def __init__(self, spec: MuxSource) -> None:
        self.spec = spec
        self.thrust: bytes | None = None  # serialized: forwarded as it came
        self.tag: int | None = None  # thrust's answer tag (thrust_tag_raw), set with it
        self.retry = False  # thrust is this source's second answer to state 0 in a row (MuxCore.forward)
        self.tail: bytes | None = None
        self.tail_fresh = False  # tail came after thrust: it is for the next thrust (kept at a new run)
        self.seen: float | None = None  # steady clock

    def alive(self, now: float) -> bool:
        return self.seen is not None and now - self.seen <= self.spec.timeout


Emit = Callable[[bytes | None, bytes], None]


class MuxCore:
    def __init__(self, cfg: MuxConfig, emit: Emit, on_switch: Callable[[str | None, str | None], None],
                 on_swap: Callable[[int, str], None] = lambda tag, to: None,
                 clock: Callable[[], float] = time.monotonic,
                 on_report: Callable[[], None] = lambda: None) -> None:
        self.cfg = cfg
        self.sources = {s.name: _Source(s) for s in cfg.sources}
        self.priority_order = cfg.by_priority()
        self.emit: Emit | None = emit  # None until the outputs are open
        self._on_switch, self._on_swap, self._clock, self._on_report = on_switch, on_swap, clock, on_report
        self._next_report_ns = 0
        self.selected = cfg.select
        self.swap_pending = cfg.swap_at >= 0
        self.swap_at_ns = round(cfg.swap_at * 1e9)
        self.active: str | None = None
        self.forwarded: int | None = None  # tag of the last forwarded answer
        self.forwarded_count = 0
        self.switches = 0
        self.open = False
        self.last_reason = ""
        self.latest_tag: int | None = None  # the newest tag any source answered (sim time, ns)
        self._untagged_forward = False  # the last forwarded answer had no tag (alive)
        self._selecting = False
        self.finished_at: int | None = None  # the sim's run finished at this sim time (run_finished)
        self.paused_at: int | None = None  # the sim's run is paused at this sim time (sim_paused)
        self._paused_wall = 0.0  # ... since this steady-clock time (its report came)

    def start(self) -> None:
        """Open the outputs (the node's are matched): from now on answers are forwarded, first the
        active source's latest answer if one came meanwhile (the answer to state 0 a sim that
        started before the outputs were matched waits for)."""
        self.open = True
        if self.active is not None and self.sources[self.active].thrust is not None:
            self.forward(self.sources[self.active])

    # --- selection -----------------------------------------------------------------------
    def choose(self, judge_timeouts: bool = True) -> str | None:
        """The source that should be active. ``judge_timeouts`` False (while serving a message):
        the active source counts as alive, because its own newer answers may still be queued
        behind the one being served; only :meth:`update` after the queues are drained may
        declare it dead (a host stall of one timeout made the mux fall back for a step)."""
        now = self._clock()
        if self.finished_at is not None or self.paused_at is not None:
            judge_timeouts = False  # no states come: silent sources are not dead (run_finished, sim_paused)
        for name in ([self.selected] if self.selected else []) + self.priority_order:
            if self.alive(name, now) or (not judge_timeouts and name == self.active):
                return name
        return None

    def alive(self, name: str, now: float) -> bool:
        """Whether source ``name`` is alive: its last answer younger than its timeout, or an answer of
        it waits to be forwarded, to a state newer than the last forwarded one. Such a source answered
        a state the active source has not: in lockstep no newer state comes until one of them answers
        it, so its silence since is the loop waiting, not its death (before, a dead active source and
        the backup that had answered went silent together, and the mux found no source alive). Once
        forwarded, its answer is no longer waiting, and its timeout counts from that answer as before."""
        src = self.sources[name]
        # (Not after an untagged forward: the last forwarded tag then says nothing of the state the sim
        # waits for, and a tagged source silent since would stay alive for good.)
        return src.alive(now) or (self._newer_than_forwarded(src) and not self._untagged_forward)

    def _newer_than_forwarded(self, src: _Source) -> bool:
        """``src`` holds an answer to a state after the last forwarded answer's (both tagged)."""
        return src.tag is not None and self.forwarded is not None and src.tag > self.forwarded

    def run_finished(self, stamp_ns: int) -> None:
        """The simulator reported its run finished at sim time ``stamp_ns``: no more states come, so
        no more answers, and a source's silence is no longer a sign that it died. Timeouts are not
        judged (no ``no source alive`` at the end of every run) until an answer starts a new run
        (tag 0: a reset) or answers a state after ``stamp_ns``; a slower source's answer to an
        earlier state, arriving after the report, changes nothing."""
        self.finished_at = stamp_ns

    def sim_paused(self, stamp_ns: int) -> None:
        """The simulator reported its lockstep run paused at sim time ``stamp_ns`` (held back by a
        lagging recorder, :class:`sim_node.lockstep.RecorderPacer`): no states come meanwhile, so no
        answers. Timeouts are not judged until the pause ends: an answer to a later state (or a new
        run's; an untagged one cannot say which state it answers) or the sim's report that it runs
        again (:meth:`sim_running`); then every source's last answer is moved later by the pause's
        length (from this report to its end), so that the pause's silence is not counted against a
        source that answers right after it, and one that died before it or meanwhile still times
        out before one that answered last (the silence before the report, about 0.1 s, counts)."""
        if self.paused_at is None:
            self._paused_wall = self._clock()
        self.paused_at = stamp_ns

    def sim_running(self, stamp_ns: int) -> None:
        """The simulator reported its run going on at sim time ``stamp_ns``: a pause reported at or
        before it is over (:meth:`sim_paused`; its end is said, so that it ends also when no source
        answers again, e.g. all died meanwhile)."""
        if self.paused_at is not None and stamp_ns >= self.paused_at:
            self._end_pause(self._clock())

    def _end_pause(self, now: float) -> None:
        # The pause's wall time (from its report to now) is not counted as any source's silence: each
        # source's last answer moves later by it (shifted, not reset: one that died before it, or during
        # it, still times out before one that answered last).
        pause = now - self._paused_wall
        for src in self.sources.values():
            if src.seen is not None:
                src.seen = min(src.seen + pause, now)
        self.paused_at = None

    def update(self, judge_timeouts: bool = True) -> bool:
        """Re-evaluate the active source; on a switch forward its latest answer (before telling
        ``on_switch``: the forward is on the loop's critical path, the report is not). True if it
        switched."""
        new = self.choose(judge_timeouts)
        if new == self.active:
            return False
        self.last_reason = self.switch_reason(self.active, new)
        self._selecting = False
        old, self.active = self.active, new
        self.switches += 1
        if new is not None and self.sources[new].thrust is not None:
            self.forward(self.sources[new])
        self._on_switch(old, new)
        return True

    def switch_reason(self, old: str | None, new: str | None) -> str:
        """Why the active source changes from ``old`` to ``new`` (before the change)."""
        if new is None:
            return "no source alive"
        if old is not None and not self.alive(old, self._clock()):
            return "timeout fallback"
        if self._selecting or old is None or new == self.selected:
            return "selected"
        return "recovered"  # a preferred source is alive again

    def status(self) -> tuple[bool, str, dict[str, str]]:
        """A periodic report: (ok, message, values). Not ok while no source is alive or the active
        one is a fallback for the preferred one (the selected source, else the highest priority)."""
        now = self._clock()
        preferred = self.selected or self.priority_order[0]
        ok = self.active is not None and self.active == preferred
        if self.active is None:
            message = "no source alive"
        elif ok:
            message = f"{self.active} active"
        else:
            message = f"{self.active} active: {preferred} is not alive"
        values = {"active": self.active or "", "selected": self.selected, "switches": str(self.switches),
                  "forwarded": str(self.forwarded_count)}
        values.update({f"alive.{n}": str(self.alive(n, now)).lower() for n in self.sources})
        return ok, message, values

    def select(self, name: str) -> str:
        """Select a source by name ("" = by priority; by topic or parameter alike); returns a
        problem, "" if none. The switch itself is :meth:`update`'s (the node's loop), reported
        as ``selected``."""
        if name and name not in self.sources:
            return f"unknown source {name!r}; sources: {list(self.sources)}"
        if name != self.selected:
            self.selected = name
            self._selecting = self.choose() != self.active
        return ""

    # --- forwarding ----------------------------------------------------------------------
    def forward(self, src: _Source) -> None:
        """Forward a source's latest answer: its tail torque, then its thrust (one pair, in that order).
        A source's second answer to state 0 in a row (``retry``: the controllers' start-up retry,
        :meth:`controller_nodes.answering.Answerer.repeat`) goes out again while state 0's is the
        newest forwarded (the first may not have reached the sim), also when it revives the source."""
        msg, tag = src.thrust, src.tag  # (the tag parsed once, in on_thrust)
        if not self.open or msg is None:
            return
        if tag is not None and self.forwarded is not None and tag <= self.forwarded \
                and not (src.retry and tag == self.forwarded == 0):
            return
        waited = self._newer_than_forwarded(src)
        self.emit(src.tail if self.cfg.tail else None, msg)  # type: ignore[misc]
        src.retry = False  # forwarded once: a later switch back to this source does not send it again
        self.forwarded_count += 1
        self._untagged_forward = tag is None
        if tag is not None:
            self.forwarded = tag
        if waited and src.seen is not None:
            # Its answer waited to be forwarded (alive): the next state goes out only now, so its silence
            # counts from now (a fallback found it silent past its timeout, and the next check, before
            # its answer to the next state came, judged it dead: `no source alive` under load).
            src.seen = max(src.seen, self._clock())

    def on_tail(self, name: str, msg: bytes) -> None:
        # Held until the thrust that follows it: the pair is forwarded together (forward).
        src = self.sources[name]
        src.tail, src.tail_fresh = msg, True

    def on_thrust(self, name: str, msg: bytes) -> None:
        src = self.sources[name]
        tag = thrust_tag_raw(msg)
        src.retry = tag == 0 and src.tag == 0  # state 0 answered again: the start-up retry (forward)
        src.thrust, src.tag, src.tail_fresh = msg, tag, False
        src.seen = self._clock()
        if self.finished_at is not None and (tag is None or tag == 0 or tag > self.finished_at):
            self.finished_at = None  # a new run, or a state after the end: a run goes on (run_finished)
        if self.paused_at is not None and tag is not None and (tag == 0 or tag > self.paused_at):
            self._end_pause(src.seen)  # the sim went on (sim_paused); an untagged answer cannot say so
        # The newest answer's tag dates the reports. Only the active (or selected) source moves it:
        # after a reset another source's answer to a state of the previous run can still arrive
        # after the new run's first answer (one source's answers arrive in order, two sources' not).
        first_of_run = tag == 0 and self.latest_tag != 0  # the first answer to a state stamped 0
        dated = tag if tag is not None and (
            tag == 0 or name == self.active or self.active is None or name == self.selected) else None
        if dated is not None and (self.latest_tag is None or dated > self.latest_tag or dated == 0):
            self.latest_tag = dated
        if tag == 0 and self.forwarded != 0:  # the first answer of a new run (sim start or reset)
            self.forwarded = None
            if first_of_run:  # (every source answers state 0: usually one periodic report at 0, not one per source)
                self._next_report_ns = 0
            # Every source is alive for one timeout from here, answer or not: the first answer of
            # a lower-priority source must not win the first step over a slower selected one. The
            # answers held from the previous run are dropped: none may be forwarded in this one, nor
            # keep its source alive as an answer waiting (alive).
            for other in self.sources.values():
                other.seen = src.seen
                if other.tag not in (None, 0):
                    other.thrust = other.tag = None
                    other.retry = False
                    if not other.tail_fresh:  # (a tail torque sent since is the new run's, for its next thrust)
                        other.tail = None
            if self.swap_pending or self.cfg.swap_at >= 0:
                self.swap_pending = self.cfg.swap_at >= 0
                self.selected = self.cfg.select
        if self.swap_pending and tag is not None and tag >= self.swap_at_ns:
            self.swap_pending = False
            self._on_swap(tag, self.cfg.swap_to)
            self.selected = self.cfg.swap_to
        if not self.update(judge_timeouts=False) and self.active == name:
            self.forward(src)
        if dated is not None and dated >= self._next_report_ns:
            # A periodic report once a second of sim time (by the answers' tags: deterministic in
            # lockstep), after the forward.
            self._next_report_ns = (dated // REPORT_PERIOD_NS + 1) * REPORT_PERIOD_NS
            self._on_report()
