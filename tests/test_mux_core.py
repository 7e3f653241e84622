"""The command mux's selection and forwarding without rclpy (:class:`controller_nodes.mux_core.MuxCore`):
priorities, live selection, the fall-back on a silent source, no step lost or doubled by a
swap, the scheduled swap and a new run at tag 0 (a fake steady clock, serialized answers)."""

from __future__ import annotations

import pytest

from controller_nodes.mux_core import MuxConfig, MuxCore, MuxSource
from sim_node import cdr
from sim_node.protocol import thrust_tag_raw

STEP = 10_000_000


class Harness:
    def __init__(self, **kw) -> None:
        self.now = 0.0
        self.out: list[tuple[bytes | None, int | None]] = []
        self.switches: list[tuple[str | None, str | None]] = []
        self.reasons: list[str] = []
        self.reports: list[int | None] = []
        srcs = (MuxSource("a", "controllers/a/cmd", 2, 0.05), MuxSource("b", "controllers/b/cmd", 1, 0.05))
        self.core = MuxCore(MuxConfig(sources=srcs, **kw), self._emit, self._switch,
                            clock=lambda: self.now, on_report=lambda: self.reports.append(self.core.latest_tag))
        self.core.open = True

    def _switch(self, old: str | None, new: str | None) -> None:
        self.switches.append((old, new))
        self.reasons.append(self.core.last_reason)

    def _emit(self, tail: bytes | None, thrust: bytes) -> None:
        self.out.append((tail, thrust_tag_raw(thrust)))

    def answer(self, name: str, k: int, tail: float | None = None) -> None:
        if tail is not None:
            self.core.on_tail(name, cdr.float64(tail))
        self.core.on_thrust(name, cdr.float64_array2(1.0, 1.0, k * STEP))

    def tags(self) -> list[int | None]:
        return [t for _, t in self.out]


def test_priority_forwarding_and_no_double_step_on_a_live_swap() -> None:
    h = Harness()
    h.answer("b", 0)  # the lower-priority source answers first: a is alive too from tag 0, and wins
    assert h.tags() == [] and h.core.active == "a"
    h.answer("a", 0)
    assert h.core.active == "a" and h.tags() == [0]
    h.answer("b", 0)  # not forwarded: b is not active
    for k in (1, 2):
        h.answer("b", k)
        h.answer("a", k)
    assert h.tags() == [0, STEP, 2 * STEP]
    assert h.core.select("c").startswith("unknown source")
    h.answer("b", 3)
    assert h.core.select("b") == "" and h.core.active == "a"  # the switch is update's (the node's loop)
    assert h.core.update() and h.core.active == "b"
    assert h.tags()[-1] == 3 * STEP  # b's latest answer at once: the swap loses no step
    h.answer("a", 3)  # a's answer to the same state: not forwarded again
    assert h.tags().count(3 * STEP) == 1 and h.switches[-1] == ("a", "b")


def test_a_silent_source_falls_back_and_a_tag_0_starts_a_new_run() -> None:
    h = Harness(tail=True)
    h.answer("a", 0, tail=0.5)
    assert h.out[-1][0] == cdr.float64(0.5)  # the pair: tail torque with its thrust
    h.now = 0.1  # a silent for longer than its timeout: once the queue is served (update), b is active
    h.answer("b", 1, tail=0.1)
    assert h.core.active == "a"  # not while serving b's answer: a's own may be queued behind it
    assert h.core.update() and h.core.active == "b" and h.out[-1] == (cdr.float64(0.1), STEP)
    h.now = 0.2  # both silent: nobody
    assert h.core.update() and h.core.active is None
    h.answer("b", 2)
    assert h.tags() == [0, STEP, 2 * STEP] and h.core.forwarded == 2 * STEP
    h.now = 0.3
    h.answer("a", 0)  # a restarted run: the forwarded memory starts again
    assert h.core.active == "a" and h.tags()[-1] == 0
    # what /diagnostics reports at each switch (controller_nodes.mux)
    assert h.switches == [(None, "a"), ("a", "b"), ("b", None), (None, "b"), ("b", "a")]
    assert h.reasons == ["selected", "timeout fallback", "no source alive", "selected", "recovered"]
    assert h.core.latest_tag == 0



def test_after_the_run_finished_silence_is_not_death_until_the_next_run() -> None:
    """The sim's ``finished`` report (MuxCore.run_finished): no ``no source alive`` at the end of a run;
    a late answer to an earlier state keeps it so; a new run (tag 0) judges timeouts again."""
    h = Harness()
    for k in range(3):
        h.answer("a", k)
        h.answer("b", k)
    h.core.run_finished(2 * STEP)
    h.now = 1.0  # both silent for far longer than their timeouts
    assert not h.core.update() and h.core.active == "a"
    h.answer("b", 1)  # a slower source's late answer to an earlier state: still finished
    h.now = 2.0
    assert not h.core.update() and h.core.active == "a"
    h.answer("b", 0)  # a reset: a new run begins, and b answers first
    assert h.core.finished_at is None and h.core.active == "a"  # a is alive for one timeout from tag 0
    h.now = 2.06  # a stays silent in the new run: it is dead, b takes over
    h.answer("b", 1)
    assert h.core.update() and h.core.active == "b" and h.reasons[-1] == "timeout fallback"
    h.core.run_finished(STEP)
    h.answer("b", 2)  # an answer to a state after the reported end: the run goes on
    assert h.core.finished_at is None
    assert h.switches == [(None, "a"), ("a", "b")]


def test_a_paused_sim_makes_no_source_dead_and_the_pause_is_not_counted_after_it() -> None:
    """The sim's ``paused`` report (MuxCore.sim_paused: a lockstep sim held back by its recorder):
    no switch while every source is silent; after the pause the silence is not counted, so the
    backup answering first does not win the step; a source that died meanwhile times out after it."""
    h = Harness()  # timeouts 0.05 s
    for k in range(3):
        h.answer("a", k)
        h.answer("b", k)
    h.now = 0.02
    h.core.sim_paused(2 * STEP)
    h.now = 1.0  # a pause far longer than the timeouts
    assert not h.core.update() and h.core.active == "a"
    h.answer("b", 2)  # a slower source's late answer to the state before the pause: still paused
    assert h.core.paused_at == 2 * STEP and not h.core.update()
    h.now = 1.01
    h.answer("b", 3)  # the sim went on; b answers the next state before a does
    assert h.core.paused_at is None and not h.core.update() and h.core.active == "a"
    h.answer("a", 3)
    assert h.tags()[-1] == 3 * STEP and h.core.active == "a"
    h.now = 1.02
    h.core.sim_paused(3 * STEP)
    h.now = 2.0
    h.answer("b", 4)  # after a second pause a has died: b's answer is held ...
    assert h.core.active == "a" and h.tags()[-1] == 3 * STEP and not h.core.update()
    h.now = 2.045  # ... until a's timeout runs out: 0.01 s before the pause + 0.04 s after it
    assert h.core.update() and h.core.active == "b" and h.reasons[-1] == "timeout fallback"
    assert h.tags()[-1] == 4 * STEP  # b's held answer at once: no step lost
    assert h.switches == [(None, "a"), ("a", "b")]


def test_switch_reasons_of_a_live_selection() -> None:
    h = Harness()
    h.answer("a", 0)
    h.answer("b", 0)
    assert h.core.select("b") == "" and h.core.update()
    assert h.core.select("") == "" and h.core.update()
    assert h.switches == [(None, "a"), ("a", "b"), ("b", "a")] and h.reasons == ["selected"] * 3


@pytest.mark.parametrize("swap_at_k", [0, 3])
def test_the_scheduled_swap_happens_with_the_first_answer_at_or_after_swap_at(swap_at_k: int) -> None:
    h = Harness(select="a", swap_at=swap_at_k * STEP / 1e9, swap_to="b")
    for k in range(6):
        h.answer("a", k)
        h.answer("b", k)
    assert h.tags() == [k * STEP for k in range(6)]
    assert h.core.active == "b" and h.core.selected == "b"
    assert h.switches[-1][1] == "b" and len(h.switches) == (1 if swap_at_k == 0 else 2)


def test_bad_configurations_are_named() -> None:
    src = MuxSource("a", "controllers/a/cmd", 1, 0.5)
    with pytest.raises(ValueError, match="at least one source"):
        MuxConfig(sources=())
    with pytest.raises(ValueError, match="unique"):
        MuxConfig(sources=(src, src))
    with pytest.raises(ValueError, match="swap_to"):
        MuxConfig(sources=(src,), swap_at=1.0, swap_to="z")
    with pytest.raises(ValueError, match="timeout"):
        MuxSource("a", "t", 1, 0.0)


def test_a_host_stall_does_not_hand_a_step_to_the_backup() -> None:
    """The mux stalled for longer than a timeout (found in realtime flights: a slow first report):
    the backup's answer served first must not be forwarded while the active source's answer to the
    same state waits in the queue behind it."""
    h = Harness()
    h.answer("a", 0)
    h.answer("b", 0)
    h.now = 0.08  # stalled: both answers to state 1 were queued meanwhile; b's is served first
    h.answer("b", 1)
    h.answer("a", 1)
    assert h.tags() == [0, STEP] and h.switches == [(None, "a")]
    assert not h.core.update() and h.core.active == "a"


def test_lockstep_a_dead_active_source_falls_back_to_the_backup_that_answered() -> None:
    """Lockstep: the active source dies before answering state 2; the backup has answered it and then
    waits (no state 3 comes), so it too is silent past its timeout when the mux judges. Was: `no source
    alive`, then the sim's late step and `selected` (found flying a third-party controller by hand)."""
    h = Harness()
    for k in (0, 1):
        h.answer("a", k)
        h.answer("b", k)
    h.answer("b", 2)  # a never answers state 2
    h.now = 0.2  # both silent past 0.05 s
    assert h.core.update() and h.core.active == "b" and h.reasons[-1] == "timeout fallback"
    assert h.tags() == [0, STEP, 2 * STEP]  # b's answer to state 2 at once: the loop goes on
    h.answer("b", 3)
    assert h.tags()[-1] == 3 * STEP
    h.now = 0.3  # now b dies too: its answer was forwarded, so its silence counts
    assert h.core.update() and h.core.active is None and h.reasons[-1] == "no source alive"
    # two sources that die together are both dead (neither holds an answer not forwarded)
    r = Harness()
    r.answer("a", 0)
    r.answer("b", 0)
    r.now = 0.1
    assert r.core.update() and r.core.active is None


def test_the_backup_a_fallback_forwards_gets_a_full_timeout_for_the_next_state() -> None:
    """Found under load in the lockstep SIGKILL flight: b's waiting answer was forwarded at the fallback,
    but its silence still counted from that answer, so the next check, before b's answer to the newly
    released state came, found it dead (`no source alive`, then `selected`)."""
    h = Harness()
    h.answer("a", 0)
    h.answer("b", 0)
    h.answer("b", 1)  # a never answers state 1
    h.now = 0.2
    assert h.core.update() and h.core.active == "b" and h.tags() == [0, STEP]
    h.now = 0.24  # b's answer to state 2 not here yet: b is still alive (its clock started at the forward)
    assert not h.core.update() and h.core.active == "b"
    h.answer("b", 2)
    assert h.tags()[-1] == 2 * STEP and h.switches == [(None, "a"), ("a", "b")]


def test_a_waiting_answer_keeps_no_source_alive_after_an_untagged_forward() -> None:
    """The review of 2026-12-22: the forwarded tag does not move with an untagged source, so a tagged
    backup silent for 10 s stayed `alive` (and a fallback to it forwarded its 10 s old answer)."""
    h = Harness(select="b")
    for k in (0, 1):  # b flies first, tagged
        h.answer("b", k)
    assert h.core.forwarded == STEP
    assert h.core.select("a") == ""
    h.core.on_thrust("a", cdr.float64_array2(1.0, 1.0, None))  # a (untagged) takes over
    assert h.core.active == "a"
    h.answer("b", 2)  # b's last answer, then it dies
    h.now = 10.0
    h.core.on_thrust("a", cdr.float64_array2(1.0, 1.0, None))
    assert h.core.status()[2]["alive.b"] == "false"


def test_a_tail_torque_sent_for_a_new_run_is_kept_at_its_start() -> None:
    """The review of 2026-12-22: a's tail torque for the new run's state 0, sent before b's answer to
    state 0 started the run, was dropped with a's answers of the previous run."""
    h = Harness(tail=True)
    h.answer("a", 0, tail=0.1)
    h.answer("a", 1, tail=0.2)
    h.core.on_tail("a", cdr.float64(0.7))  # a reset: a's torque for the new state 0 ...
    h.answer("b", 0)  # ... then b's answer to state 0 starts the new run
    h.core.on_thrust("a", cdr.float64_array2(1.0, 1.0, 0))
    assert h.out[-1] == (cdr.float64(0.7), 0)


def test_a_report_once_a_second_of_sim_time() -> None:
    h = Harness()
    for k in range(250):
        h.answer("a", k)
    assert h.reports == [0, 100 * STEP, 200 * STEP]
    h.answer("a", 0)  # a new run: reports start again
    assert h.reports[-1] == 0


def test_a_repeated_answer_to_state_0_is_forwarded_again_but_a_swap_doubles_nothing() -> None:
    """The controllers' start-up retry (controller_nodes.answering.START_RETRY_S): the active source's
    second answer to state 0, while state 0's is the newest forwarded, goes out again (the first may not
    have reached the sim); once a later state was forwarded it does not; a swap at tag 0 to a source
    that answered state 0 does not forward it a second time (no retry of that source's)."""
    h = Harness()
    h.answer("a", 0, tail=0.1)
    h.answer("a", 0, tail=0.1)
    assert h.tags() == [0, 0]
    h.answer("b", 0)
    assert h.core.select("b") == "" and h.core.update() and h.core.active == "b"
    assert h.tags() == [0, 0]  # b's answer to state 0: not a retry of b's, state 0 was forwarded
    h.answer("b", 1)
    h.answer("b", 0)  # a new run (a reset) starts at tag 0: forwarded as the run's first answer
    assert h.tags() == [0, 0, STEP, 0]
    h.answer("b", 1)
    h.answer("a", 1)
    h.answer("b", 1)  # a repeated answer to a later state: never forwarded twice
    assert h.tags() == [0, 0, STEP, 0, STEP]


def test_a_retry_that_revives_a_timed_out_source_is_forwarded_once() -> None:
    """At start-up the retry comes a START_RETRY_S (1 s) after the lost first answer, beyond the source's
    timeout: the source went silent and the retry revives it; the switch forwards it (once: switching
    away and back does not send it a third time)."""
    h = Harness()
    h.answer("a", 0)
    assert h.tags() == [0]
    h.now += 1.0
    h.core.update()
    assert h.core.active is None  # both silent beyond their timeout
    h.answer("a", 0)
    assert h.core.active == "a" and h.tags() == [0, 0]
    h.answer("b", 0)
    assert h.core.select("b") == "" and h.core.update() and h.core.select("a") == "" and h.core.update()
    assert h.core.active == "a" and h.tags() == [0, 0]


def test_answers_before_the_outputs_open_are_held_and_the_latest_goes_out_at_start() -> None:
    """wait_for_subscribers: the node opens the outputs (MuxCore.start) once they are matched; an answer
    that came before is not lost: start forwards the active source's latest one, once."""
    h = Harness()
    h.core.open = False
    h.answer("a", 0)
    assert h.tags() == [] and h.core.active == "a"
    h.core.start()
    assert h.tags() == [0]
    h.answer("a", 1)
    assert h.tags() == [0, STEP]
    with pytest.raises(ValueError, match="wait_for_subscribers"):
        MuxConfig(sources=(MuxSource("a", "controllers/a/cmd", 1, 0.5),), wait_for_subscribers=-1)



def test_a_pause_ends_with_the_sims_running_report_when_no_source_answers_again() -> None:
    """Every source died during the pause: no answer can end it, the sim's ``running`` report does
    (MuxCore.sim_running), and their silence is judged from there (a report older than the pause
    changes nothing; an untagged answer does not end a pause either)."""
    h = Harness()  # timeouts 0.05 s
    h.answer("a", 0)
    h.answer("b", 0)
    h.now = 0.02
    h.core.sim_paused(0)
    h.now = 1.0
    h.core.on_thrust("b", cdr.float64_array2(1.0, 1.0, None))  # untagged: which state it answers is unknown
    assert h.core.paused_at == 0 and not h.core.update() and h.core.active == "a"
    h.core.sim_running(-1)  # (stamped before the pause: not its end)
    assert h.core.paused_at == 0
    h.now = 2.0
    h.core.sim_running(0)
    assert h.core.paused_at is None and not h.core.update()  # a: 0.02 s of silence counted so far
    h.now = 2.04  # a: 0.02 before the pause + 0.04 after it; b answered (untagged) during it
    assert h.core.update() and h.core.active == "b" and h.reasons[-1] == "timeout fallback"
    h.now = 2.06
    assert h.core.update() and h.core.active is None and h.reasons[-1] == "no source alive"
