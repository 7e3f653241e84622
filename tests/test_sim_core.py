"""The rclpy-free cores of the lockstep loop: the CDR codecs against rclpy's serializer, the
simulator's pairing / hold / checks / motor cut (:class:`sim_node.lockstep.SimCore`), and the
controller's answering (:class:`controller_nodes.answering.Answerer`); driven in one process,
sim and controller exchange the same bytes as on the graph and must fly exactly as
:func:`controller_nodes.runner.run`."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float64, Float64MultiArray

from controller_nodes.answering import Answerer, BadState, UnusableCommand
from controller_nodes.pd import PDController, PDGains
from controller_nodes.runner import run as run_loop
from sim_node import cdr
from sim_node import ros_messages as rm
from sim_node.lockstep import (
    SimCore,
    SimNodeConfig,
    StepMessages,
)
from sim_node.params import VehicleParams
from sim_node.protocol import TailPairing, tag_thrust, thrust_tag, thrust_tag_raw


@pytest.mark.parametrize("tail", [False, True])
def test_step_messages_match_the_message_builders(tail: bool) -> None:
    v = VehicleParams.for_tail(tail)
    x = np.linspace(-0.7, 1.3, v.state_dim)
    f = np.linspace(2.0, -1.0, len(v.coordinate_names))
    msgs = StepMessages(v)
    t = 12_340_000_000
    # padding bytes of rclpy's serializer are not zeroed: compare decoded messages
    assert deserialize_message(msgs.state(t, x, f), rm.JointState) == rm.state_msg(v, t, x, f)
    assert deserialize_message(msgs.odom(t, x), rm.Odometry) == rm.odom_msg(v, t, x)
    assert msgs.clock(t) == serialize_message(rm.clock_msg(t))
    assert deserialize_message(msgs.rotor_thrust(np.array([1.5, 2.5])), Float64MultiArray) == \
        rm.rotor_thrust_msg(np.array([1.5, 2.5]))
    assert deserialize_message(msgs.rotor_thrust(np.array([1.5, 2.5]), t), Float64MultiArray) == \
        rm.rotor_thrust_msg(np.array([1.5, 2.5]), t)
    assert cdr.float64(-0.25) == serialize_message(Float64(data=-0.25))
    # and each decodes exactly as rclpy's own serialization of the same message does
    for packed, msg in ((msgs.state(t, x, f), rm.state_msg(v, t, x, f)), (msgs.odom(t, x), rm.odom_msg(v, t, x)),
                        (msgs.clock(t), rm.clock_msg(t)),
                        (msgs.rotor_thrust(np.array([1.5, 2.5])), rm.rotor_thrust_msg(np.array([1.5, 2.5]))),
                        (msgs.rotor_thrust(np.array([1.5, 2.5]), t), rm.rotor_thrust_msg(np.array([1.5, 2.5]), t))):
        assert deserialize_message(packed, type(msg)) == deserialize_message(serialize_message(msg), type(msg))


def test_tail_torques_are_dated_by_the_thrust_that_follows_even_out_of_order() -> None:
    """The recorder's pairing (runlog.recorder_node): tail_k, tail_k+1, thrust_k, thrust_k+1 must log
    tail_k at thrust_k's tag and tail_k+1 at thrust_k+1's, never at the latest state's stamp."""
    pair = TailPairing(limit=3)
    latest_state = 30
    assert pair.on_tail("tau0", latest_state) == []
    assert pair.on_tail("tau1", latest_state) == []  # the next torque before thrust 0
    assert pair.on_thrust(10) == [("tau0", 10)]
    assert pair.on_thrust(20) == [("tau1", 20)]
    assert pair.on_thrust(30) == []  # a thrust without a torque
    # in order works as before
    assert pair.on_tail("tau3", latest_state) == [] and pair.on_thrust(40) == [("tau3", 40)]
    # torques without thrusts: bounded, the oldest overflows; the rest are flushed at the end
    for i in range(3):
        assert pair.on_tail(f"x{i}", 50) == []
    assert pair.on_tail("x3", 50) == [("x0", 50)]
    assert pair.flush(60) == [("x1", 60), ("x2", 60), ("x3", 60)] and pair.flush(60) == []
    with pytest.raises(ValueError, match="limit"):
        TailPairing(limit=0)


@pytest.mark.parametrize("tag", [None, 0, 10_000_000, 1_230_000_000, 123_456_789_012_345])
def test_thrust_codec_round_trips_with_the_tag(tag: int | None) -> None:
    data = cdr.float64_array2(1.5, 2.5, tag)
    msg = deserialize_message(data, Float64MultiArray)
    assert list(msg.data) == [1.5, 2.5] and thrust_tag(msg) == tag and thrust_tag_raw(data) == tag
    ref = rm.thrust_cmd_msg(np.array([1.5, 2.5]))
    ref = tag_thrust(ref, tag) if tag is not None else ref
    assert msg == ref
    label, values = cdr.float64_array(serialize_message(ref))
    assert values == (1.5, 2.5) and (label is None if tag is None else label == f"answers_ns={tag}")


@pytest.mark.parametrize("tail", [False, True])
def test_joint_state_decoder_gives_the_full_parse_for_any_message(tail: bool) -> None:
    """The fast path (the sim's fixed layout) and everything that leaves it equal cdr.joint_state."""
    v = VehicleParams.for_tail(tail)
    msgs, dec = StepMessages(v), cdr.JointStateDecoder()
    rng = np.random.default_rng(3)
    n = v.state_dim // 2
    for k in range(4):  # the first learns the layout, the rest take the fast path
        data = msgs.state(10_000_000 * k + 3 * 10**9, rng.normal(size=v.state_dim), rng.normal(size=n))
        assert dec.decode(data) == cdr.joint_state(data)
    assert dec._size == len(data)  # the layout was learnt
    other = rm.state_msg(v, 5, np.arange(float(v.state_dim)), np.zeros(n))
    other.name = list(other.name)[::-1]  # same size, other names: a full parse
    raw = serialize_message(other)
    assert len(raw) == len(data) and dec.decode(raw) == cdr.joint_state(raw)
    assert dec.decode(data) == cdr.joint_state(data)  # and back
    other = rm.state_msg(v, 5, np.arange(float(v.state_dim)), np.zeros(n))
    other.header.frame_id = "map"  # another frame: other constant bytes
    raw = serialize_message(other)
    assert dec.decode(raw) == cdr.joint_state(raw)
    uneven = rm.state_msg(v, 5, np.zeros(v.state_dim), np.zeros(n))
    uneven.velocity = [1.0]
    raw = serialize_message(uneven)
    assert dec.decode(raw) == cdr.joint_state(raw)
    for cut in (len(data) - 1, len(data) // 2, 3):  # cut short: as the full parse (a ValueError inside q, q_dot)
        try:
            expected = cdr.joint_state(data[:cut])
        except ValueError:
            with pytest.raises(ValueError):
                dec.decode(data[:cut])
        else:
            assert cut == len(data) - 1 and dec.decode(data[:cut]) == expected  # only the efforts are cut


def test_decoders_reject_garbage_with_a_message() -> None:
    for bad in (b"", b"\x00\x01\x00\x00\x05", b"\x00\x01\x00\x00" + b"\xff" * 16):
        with pytest.raises(ValueError):
            cdr.joint_state(bad)
        with pytest.raises(ValueError):
            cdr.float64_array(bad)
    with pytest.raises(ValueError, match="too short"):
        cdr.float64_value(b"\x00\x01\x00\x00")


def _core(**kw) -> SimCore:
    core = SimCore(SimNodeConfig(**kw))
    core.restart()
    return core


def test_lockstep_pairs_by_tag_counts_stale_rejects_and_clamps() -> None:
    core = _core(start=(0.5, 0.0))
    core.on_thrust(10_000_000, [1.0, 1.0])  # answers a state not published yet: stale
    assert core.count.stale_replies == 1 and not core.answered
    core.on_thrust(0, [float("nan"), 1.0])  # the answer, unusable: ends the wait, held command
    assert core.answered and core.count.rejected_commands == 1 and "non-finite" in core.count.last_problem
    core.answered = False
    core.on_thrust(0, [1.0])
    assert core.count.rejected_commands == 2 and "2 values" in core.count.last_problem
    core.on_thrust(0, [-1.0, 99.0])
    assert core.count.clamped_commands == 1 and core.held[:2].tolist() == [0.0, core.vehicle.f_max]
    core.step()
    assert core.awaiting == 10_000_000 and core.k == 1 and not core.answered
    assert core.world.last_command.tolist() == [0.0, core.vehicle.f_max]
    core.on_thrust(0, [2.0, 2.0])  # the answer to a state already stepped: stale, ignored
    assert core.count.stale_replies == 2 and not core.answered
    core.on_thrust(None, [2.0, 2.0])  # untagged: answers the current state
    assert core.answered and core.held.tolist() == [2.0, 2.0]
    core.late()
    assert core.count.late_steps == 1 and "late step 1" in core.count.last_problem
    assert core.report()["stale_replies"] == "2" and core.status()[0] == 1


def test_thrust_values_of_any_sequence_type_are_checked_alike() -> None:
    """The decoded tuple (the fast path), lists and arrays: the same checks and the same hold."""
    for values in ((1.0, 2.0), [1.0, 2.0], np.array([1.0, 2.0])):
        core = _core(start=(0.5, 0.0))
        core.on_thrust(0, values)
        assert core.answered and core.held.tolist() == [1.0, 2.0]
    for bad, why in (((float("inf"), float("-inf")), "non-finite"), ((1.0, float("nan")), "non-finite"),
                     ((1.0,), "2 values"), ((1.0, 2.0, 3.0), "2 values")):
        core = _core(start=(0.5, 0.0))
        core.on_thrust(0, bad)
        assert core.count.rejected_commands == 1 and why in core.count.last_problem
        assert core.held.tolist() == [0.0, 0.0]


def test_tail_torque_is_clamped_and_a_silent_controller_cuts_the_motors() -> None:
    core = _core(vehicle=VehicleParams.with_tail(), start=(0.5, 0.0), command_timeout=0.05)
    lim = core.vehicle.tail_torque_max
    core.on_tail(10.0)
    assert core.held[2] == lim and core.count.clamped_commands == 1
    core.reject_tail("tail torque is not finite: nan")
    assert core.count.rejected_commands == 1
    core.on_thrust(0, [3.0, 3.0])
    for _ in range(6):  # up to 0.05 s old: the command still holds
        core.step()
    assert core.count.motor_cut_steps == 0 and core.world.last_command.tolist() == [3.0, 3.0, lim]
    core.step()
    assert core.count.motor_cut_steps == 1 and core.world.last_command.tolist() == [0.0, 0.0, 0.0]


def test_realtime_takes_any_newer_answer_and_times_its_ticks() -> None:
    core = _core(mode="realtime")
    for _ in range(3):
        core.step()
    core.on_thrust(30_000_000, [1.0, 1.0])
    core.on_thrust(20_000_000, [2.0, 2.0])  # older than the held one
    assert core.held.tolist() == [1.0, 1.0] and core.count.stale_replies == 1
    core.tick(1.0, 1.0)
    core.tick(1.011, 1.01)
    core.tick(1.04, 1.02)  # more than a period late
    assert core.count.missed_steps == 1 and len(core.jitter) == 2
    assert math.isclose(core.jitter[0], 0.001, abs_tol=1e-9)


def test_realtime_after_a_reset_an_answer_from_the_previous_run_is_stale() -> None:
    """An answer to a state of the run before a reset, still in flight, is tagged later than the
    new run's states: taken as the newest, it would make every answer of the new run stale and
    leave the motors cut (found by probing the reset service in realtime)."""
    core = _core(mode="realtime", start=(0.5, 0.0))
    for _ in range(251):
        core.step()
    core.on_thrust(2_510_000_000, [1.0, 1.0])
    core.restart()
    core.on_thrust(2_500_000_000, [3.0, 3.0])  # in flight across the reset: from the future now
    assert core.count.stale_replies == 1 and core.held.tolist() == [0.0, 0.0]
    core.on_thrust(0, [2.0, 2.0])  # the new run's first answer
    core.step()
    core.on_thrust(10_000_000, [2.5, 2.5])
    assert core.held.tolist() == [2.5, 2.5] and core.count.stale_replies == 1


def test_answerer_names_what_is_wrong_with_a_state() -> None:
    v = VehicleParams.no_tail()
    ans = Answerer(v, PDController(v, PDGains.default(False)), (0.0, 0.0))
    good = StepMessages(v).state(10_000_000, np.zeros(6), np.zeros(3))
    t, tail, thrust = ans.answer(good)
    assert t == 10_000_000 and tail is None and thrust_tag_raw(thrust) == t
    bad = rm.state_msg(v, 0, np.zeros(6), np.zeros(3))
    bad.name = ["p_x", "p_y", "psi"]
    with pytest.raises(BadState, match="lacks joint"):
        ans.answer(serialize_message(bad))
    bad = rm.state_msg(v, 0, np.zeros(6), np.zeros(3))
    bad.position[1] = float("inf")
    with pytest.raises(BadState, match="non-finite"):
        ans.answer(serialize_message(bad))
    reordered = rm.state_msg(v, 0, np.arange(6.0), np.zeros(3))
    reordered.name, reordered.position = ["theta", "p_x", "p_y"], [2.0, 0.0, 1.0]
    reordered.velocity = [5.0, 3.0, 4.0]
    assert ans.state(serialize_message(reordered))[1].tolist() == list(np.arange(6.0))

    class Broken:
        vehicle = v

        def reset(self) -> None:
            pass

        def compute(self, error: np.ndarray) -> np.ndarray:
            return np.array([1.0, float("nan")])

    with pytest.raises(UnusableCommand):
        Answerer(v, Broken(), (0.0, 0.0)).answer(good)  # type: ignore[arg-type]


@pytest.mark.parametrize("tail", [False, True])
def test_core_and_answerer_in_lockstep_fly_as_the_runner(tail: bool) -> None:
    """The graph's protocol without DDS: state bytes -> Answerer -> command bytes -> SimCore."""
    v = VehicleParams.for_tail(tail)
    start = (1.0, -0.5)
    cfg = SimNodeConfig(vehicle=v, start=start, duration=1.0, goal=(0.2, 0.1))
    core, msgs = SimCore(cfg), StepMessages(v)
    ans = Answerer(v, PDController(v, PDGains.default(tail)), cfg.goal)
    core.restart()
    states = [core.state.copy()]
    while not core.done:
        _, tail_bytes, thrust = ans.answer(msgs.state(core.now_ns, core.state, core.world.last_forces))
        if tail_bytes is not None:
            core.on_tail(cdr.float64_value(tail_bytes))
        _label, values = cdr.float64_array(thrust)
        core.on_thrust(thrust_tag_raw(thrust), values)
        assert core.answered
        core.step()
        states.append(core.state.copy())
    ref = run_loop(PDController(v, PDGains.default(tail)), cfg.start_state, 1.0, goal=cfg.goal)
    assert np.max(np.abs(np.array(states) - ref.states)) <= 1e-9
    assert core.count.motor_cut_steps == 0 and core.count.steps == 100


def test_a_repeated_state_is_answered_once() -> None:
    """The sim re-publishes an unanswered state 0 at start-up (sim_node.node): the controller node answers
    the first copy only (Answerer.repeat), a new state (even stamped 0 again, after a reset) as usual."""
    v = VehicleParams.no_tail()
    msgs = StepMessages(v)
    ans = Answerer(v, PDController(v, PDGains.thesis(False)), (0.0, 0.0))
    x = np.array([2.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    zero = msgs.state(0, x, np.zeros(3))
    assert not ans.repeat(zero) and ans.repeat(zero) and ans.repeat(zero)
    nxt = msgs.state(10_000_000, x, np.zeros(3))
    assert not ans.repeat(nxt) and not ans.repeat(zero)


def test_state_0_still_re_published_a_second_after_its_answer_is_answered_again() -> None:
    """The start-up retry: an answer written before the writer matched the mux (or the mux's forward
    before it matched the sim) is lost, and the sim keeps re-publishing state 0: a copy START_RETRY_S
    or more after the answer is answered again, once per START_RETRY_S; a later state never is."""
    from controller_nodes.answering import START_RETRY_S

    v = VehicleParams.no_tail()
    msgs = StepMessages(v)
    ans = Answerer(v, PDController(v, PDGains.thesis(False)), (0.0, 0.0))
    x = np.array([2.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    zero = msgs.state(0, x, np.zeros(3))
    t = 100.0
    assert not ans.repeat(zero, t)
    assert ans.repeat(zero, t + 0.05) and ans.repeat(zero, t + START_RETRY_S - 0.01)  # the answer may be in flight
    assert not ans.repeat(zero, t + START_RETRY_S)  # a retry: answered again ...
    assert ans.repeat(zero, t + START_RETRY_S + 0.5)  # ... and the next one a START_RETRY_S later
    assert not ans.repeat(zero, t + 2 * START_RETRY_S)
    first = ans.answer(zero)
    assert ans.answer(zero) == first  # a retry's answer is the first one, byte for byte (the controller is reset)
    later = msgs.state(10_000_000, x, np.zeros(3))
    assert not ans.repeat(later, t + 3) and ans.repeat(later, t + 3 + 10 * START_RETRY_S)


def test_recorder_pacer_holds_the_sim_within_the_lag_until_the_recorder_is_gone() -> None:
    from sim_node.lockstep import RecorderPacer

    p = RecorderPacer(max_lag_s=0.5, stall_s=2.0)
    assert not p.behind(10 * 10**9, 0.0)  # no recorder heard: never wait
    p.on_progress(1 * 10**9, wall=100.0)
    assert not p.behind(1_500_000_000, 100.1)  # exactly the lag: go on
    assert p.behind(1_510_000_000, 100.1)  # beyond it: wait
    assert p.behind(1_510_000_000, 101.9)
    assert not p.behind(1_510_000_000, 102.0)  # silent for stall_s: taken as gone
    p.on_progress(1_500_000_000, wall=102.5)
    assert not p.behind(1_510_000_000, 102.6)
    assert not RecorderPacer(max_lag_s=0.0).behind(10**12, 0.0)  # 0 = off
    expected = RecorderPacer(max_lag_s=0.5, expected=True)
    expected.start(wall=5.0)  # a recorder is part of the graph: counted from sim time 0
    assert not expected.behind(500_000_000, 5.1) and expected.behind(510_000_000, 5.1)
    # the end of a run: a tighter lag (the sim waits until the recorder is within a few steps)
    assert expected.behind(200_000_000, 5.1, max_lag_ns=100_000_000)
    assert not expected.behind(100_000_000, 5.1, max_lag_ns=100_000_000)
    assert not expected.behind(200_000_000, 7.0, max_lag_ns=100_000_000)  # still bounded by stall_s


def test_stamp_of_a_clock_message_and_a_short_one() -> None:
    assert cdr.stamp_ns(cdr.clock(12_345_678_901)) == 12_345_678_901
    with pytest.raises(ValueError, match="too short"):
        cdr.stamp_ns(b"\x00\x01\x00\x00\x01")


@pytest.mark.parametrize("name", ["settle_time", "recorder_max_lag"])
def test_negative_or_infinite_waits_are_refused(name: str) -> None:
    from sim_node.lockstep import SimNodeConfig

    for bad in (-1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match=f"{name} must be >= 0 s"):
            SimNodeConfig(**{name: bad})


def test_a_duration_beyond_what_sim_time_counts_is_refused() -> None:
    from sim_node.lockstep import MAX_DURATION_S, SimNodeConfig

    assert SimNodeConfig(duration=MAX_DURATION_S).steps == round(MAX_DURATION_S / 0.01)
    with pytest.raises(ValueError, match="duration must be at most 1e"):
        SimNodeConfig(duration=1e308)


def test_sample_ring_keeps_the_newest_samples_in_fixed_memory() -> None:
    from sim_node.lockstep import SampleRing, percentile_ms

    ring = SampleRing(4)
    assert len(ring) == 0 and math.isnan(percentile_ms(ring.values(), 50))
    for v in range(1, 7):  # 1..6: 1 and 2 fall out
        ring.append(float(v))
    assert len(ring) == 4 and [ring[i] for i in range(4)] == [3.0, 4.0, 5.0, 6.0]
    assert sorted(ring.values().tolist()) == [3.0, 4.0, 5.0, 6.0]
    assert sorted(ring.last(2).tolist()) == [5.0, 6.0] and len(ring.last(10)) == 4
    with pytest.raises(IndexError):
        ring[4]


def test_run_states() -> None:
    """waiting, running, paused (held back by the recorder), finished: the report's ``state``."""
    core = _core(start=(0.5, 0.0))
    assert core.run_state == "waiting"
    core.wall_start = 0.0
    assert core.run_state == "running"
    core.paused = True
    assert core.run_state == "paused" and core.report()["state"] == "paused" and core.status() == (0, "paused")
    core.done = True
    assert core.run_state == "finished"


def test_status_level_says_how_things_stand_now_and_the_counters_keep_the_history() -> None:
    """diagnostic_msgs conventions: a late step makes the next report WARN, not every report after it;
    the final report judges the whole run; leaving the box is ERROR."""
    core = _core(start=(0.5, 0.0))
    assert core.status() == (0, "waiting")
    core.late()
    level, message = core.status()
    assert level == 1 and message.startswith("1 late steps since the last report") and "late step 0" in message
    assert core.status()[0] == 0 and core.report()["late_steps"] == "1"  # the history stays in the counters
    level, message = core.status(final=True)
    assert level == 1 and "in this run" in message
    core.on_thrust(None, [99.0, 1.0])  # clamped only: saturation, not a fault, but said
    level, message = core.status()
    assert level == 0 and message.startswith("waiting; 1 clamped commands since the last report")
    core.terminated = True
    assert core.status()[0] == 2 and "left the box" in core.status()[1]


def test_a_sim_core_is_built_with_numpy_percentile_warm() -> None:
    """The realtime loop's first report with samples must not pay numpy's first-percentile set-up
    (~20 ms, two 10 ms periods: most of it the lazy import of ``numpy.ma``): SimCore's construction
    pays it. Checked in a fresh interpreter by that import, not by a time (the machines are noisy)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from sim_node.lockstep import SimCore, SimNodeConfig\n"
        "from sim_node.params import VehicleParams\n"
        "before = 'numpy.ma' in sys.modules\n"
        "SimCore(SimNodeConfig(vehicle=VehicleParams.no_tail(), mode='realtime'))\n"
        "print(before, 'numpy.ma' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split()[-2:] == ["False", "True"], out.stdout  # not imported before; set up by SimCore


def test_a_finished_runs_reports_judge_that_run_and_a_reset_starts_a_new_one() -> None:
    """Helper review 2026-12-22: a run with 7 rejected commands ended on an OK 'finished' report (the level
    judged only the time since the previous report), and after a mid-run reset steps/s divided the new
    run's steps by the old run's wall time."""
    core = _core(start=(0.5, 0.0), duration=0.02)
    core.on_thrust(0, [float("nan"), 1.0])  # rejected
    assert core.status()[0] == 1
    assert core.status()[0] == 0  # reported: the next periodic report is OK again
    level, message = core.status(final=True)  # a finished run's reports (sim_node.node) judge the whole run
    assert level == 1 and message.startswith("1 rejected commands in this run"), message
    old_start = core.wall_start = time.perf_counter() - 100.0  # a run 100 s old ...
    core.restart()  # ... reset: the new run is judged on its own, and its rate counts from the reset
    assert core.status(final=True) == (0, "running")
    assert core.wall_start > old_start + 99.0 and core.wall_end is None  # (no elapsed-time bound: load)
    assert core.report()["rejected_commands"] == "1"  # the counters keep the history


def test_a_command_before_the_run_answers_nothing_and_untagged_answers_are_noted() -> None:
    core = SimCore(SimNodeConfig(start=(0.5, 0.0)))
    core.on_thrust(None, [1.0, 1.0])  # during the node's wait for its graph
    assert core.count.stale_replies == 1 and core.thrust_time_ns is None and not core.untagged_answers
    core.restart()
    core.on_thrust(None, [1.0, 1.0])
    assert core.answered and core.untagged_answers  # the node now drops what is queued before each state
    core.dropped_queued(3)
    assert core.count.stale_replies == 4


def test_a_run_of_problem_steps_is_reported_at_its_first_and_then_every_0_1_s() -> None:
    """A stall of late steps (or a burst of bad commands) reported each step made ~0.7 ms of work a step
    while the loop was behind (121 reports in 2.13 s of a stalled realtime flight, 2026-12-22)."""
    core = _core(start=(0.5, 0.0))
    due = []
    for _ in range(60):  # 0.6 s of late steps
        core.late()
        if core.diagnostics_due():
            due.append(core.k)
            core.problem_this_step = False  # (the node's report clears it)
        core.step()
    assert due == [0, 10, 20, 30, 40, 50]
    assert core.count.late_steps == 60
    for _ in range(30):  # quiet: the period's report only
        core.diagnostics_due()
        core.step()
    core.late()  # a lone problem after a quiet while: at once
    assert core.diagnostics_due()
    core.problem_this_step = False
    for _ in range(200):  # to just after a periodic report ...
        core.step()
        if core.diagnostics_due():
            break
    core.step()
    core.late()  # ... a problem is still reported at once (the review of 2026-12-22: it waited 0.1 s)
    assert core.diagnostics_due()
