"""runlog.recording.RecordingCore without a ROS graph: the log time of each topic, time-jump marks,
repeated states, progress reports, tail-torque pairing and the channels of silent topics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from rclpy.serialization import serialize_message

from runlog.recording import PROGRESS_EVERY, RecordingCore
from runlog.writer import RunWriter
from sim_node import cdr
from sim_node import ros_messages as rm
from sim_node.params import VehicleParams

STATE, CLOCK, DIAG, CMD, TAIL, THRUST = ("/birotor/state", "/clock", "/diagnostics", "/birotor/cmd/thrust",
                                         "/birotor/cmd/tail_torque", "/birotor/rotor_thrust")
MS = 1_000_000


def _core(path: Path, warnings: list[str]) -> RecordingCore:
    core = RecordingCore(RunWriter(path, {}), lambda topic: [], warnings.append)
    for topic, type_name in ((CLOCK, rm.CLOCK_TYPE), (DIAG, "diagnostic_msgs/msg/DiagnosticArray"),
                             (CMD, rm.RELATIVE_TOPICS["cmd/thrust"]), (TAIL, rm.RELATIVE_TOPICS["cmd/tail_torque"]),
                             (THRUST, rm.RELATIVE_TOPICS["rotor_thrust"]), (STATE, rm.RELATIVE_TOPICS["state"])):
        core.add_topic(topic, type_name)
    return core


def _state(t_ns: int, x: float = 1.0) -> bytes:
    v = VehicleParams.no_tail()
    return serialize_message(rm.state_msg(v, t_ns, np.array([x, 0.0, 0.0, 0.0, 0.0, 0.0]), np.zeros(3)))


def _diagnostics(t_ns: int) -> bytes:
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    msg = DiagnosticArray(status=[DiagnosticStatus(name="birotor/mux", message="None -> pd: selected")])
    msg.header.stamp = rm.time_msg(t_ns)
    return serialize_message(msg)


def _step(core: RecordingCore, t_ns: int) -> bool:
    due = core.state(STATE, _state(t_ns))
    core.clock(CLOCK, cdr.clock(t_ns))
    core.command(CMD, cdr.float64_array2(1.0, 1.0, t_ns))
    return due


def _read(path: Path) -> tuple[list[tuple[str, int]], dict[str, dict[str, str]], set[str]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        messages = [(channel.topic, message.log_time)
                    for _, channel, message in reader.iter_messages(log_time_order=False)]
        marks = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        summary = reader.get_summary()
        assert summary is not None
        channels = {c.topic for c in summary.channels.values()}
    return messages, marks, channels


def test_a_diagnostics_stamp_far_behind_is_logged_at_the_latest_step_and_marks_no_jump(tmp_path: Path) -> None:
    """The mux stamps its reports 0 while its sources send untagged answers: no 'simulator restarted',
    and the states' times are not reset (a review found both)."""
    warnings: list[str] = []
    core = _core(tmp_path / "run.mcap", warnings)
    for k in range(101):
        _step(core, k * 10 * MS)
    core.diagnostics(DIAG, _diagnostics(0))
    core.diagnostics(DIAG, _diagnostics(990 * MS))  # a step behind (the mux's usual lag): its own stamp
    core.command(CMD, cdr.float64_array2(1.0, 1.0))  # untagged: the latest state's time, not 0
    core.finish()
    core.writer.close()
    messages, marks, _ = _read(tmp_path / "run.mcap")
    assert not warnings and core.jumps == 0 and not [n for n in marks if n.startswith("time_jump")]
    assert [t for topic, t in messages if topic == DIAG] == [1000 * MS, 990 * MS]
    assert messages[-1] == (CMD, 1000 * MS)
    assert core.last_state_ns == 1000 * MS


def test_a_state_stamped_earlier_marks_a_jump_and_the_new_epoch_goes_on(tmp_path: Path) -> None:
    warnings: list[str] = []
    core = _core(tmp_path / "run.mcap", warnings)
    for k in range(51):
        _step(core, k * 10 * MS)
    written = core.writer.messages_written
    for k in range(3):  # the simulator restarted: state 0 again (another start), /clock follows: one mark
        core.state(STATE, _state(k * 10 * MS, x=2.0))
        core.clock(CLOCK, cdr.clock(k * 10 * MS))
    core.finish()
    core.writer.close()
    _, marks, _ = _read(tmp_path / "run.mcap")
    assert marks["time_jump"] == {"from_ns": str(500 * MS), "to_ns": "0", "jump": "1",
                                  "message_index": str(written)}
    assert core.jumps == 1 and len(warnings) == 1 and "jumped back from 0.500 s to 0.000 s" in warnings[0]
    assert core.last_state_ns == 20 * MS


def test_repeated_state_progress_tail_pairing_and_silent_channels(tmp_path: Path) -> None:
    core = _core(tmp_path / "run.mcap", [])
    state0 = _state(0)
    assert core.state(STATE, state0) is False
    assert core.state(STATE, state0) is False  # state 0 re-published while unanswered: not written again
    due = [core.state(STATE, _state(k * 10 * MS)) for k in range(1, 3 * PROGRESS_EVERY)]
    # every PROGRESS_EVERY-th state written (state 0 the first): states 9, 19, 29
    assert [k + 1 for k, d in enumerate(due) if d] == [n * PROGRESS_EVERY - 1 for n in (1, 2, 3)]
    # A thrust that comes after the next torque: each torque is logged with its own thrust's time.
    core.tail(TAIL, cdr.float64(0.1))
    core.tail(TAIL, cdr.float64(0.2))
    core.command(CMD, cdr.float64_array2(1.0, 1.0, 100 * MS))
    core.command(CMD, cdr.float64_array2(1.0, 1.0, 110 * MS))
    core.tail(TAIL, cdr.float64(0.3))  # its thrust never comes: logged at close, at the latest state
    core.rotor_thrust(THRUST, cdr.float64_array2(2.0, 2.0, 50 * MS))  # tagged: its step
    core.finish()
    core.writer.close()
    messages, _, channels = _read(tmp_path / "run.mcap")
    assert core.counts[STATE] == 3 * PROGRESS_EVERY
    assert [t for topic, t in messages if topic == TAIL] == [100 * MS, 110 * MS, (3 * PROGRESS_EVERY - 1) * 10 * MS]
    assert [t for topic, t in messages if topic == THRUST] == [50 * MS]
    assert {CLOCK, DIAG} <= channels  # never a message: listed all the same


def test_odom_untagged_rotor_thrust_and_a_restarted_sims_first_report(tmp_path: Path) -> None:
    """odom at its stamp; an untagged rotor_thrust (another simulator) at the latest step; a restarted
    simulator's first report, before its first state: logged at the old run's last step, and the state
    that follows marks the one jump (closing the chunk: the writer's chunk timing starts again)."""
    v = VehicleParams.no_tail()
    odom = "/birotor/odom"
    core = _core(tmp_path / "run.mcap", [])
    core.add_topic(odom, rm.RELATIVE_TOPICS["odom"])
    for k in range(101):
        _step(core, k * 10 * MS)
        core.stamped(odom, serialize_message(rm.odom_msg(v, k * 10 * MS, np.zeros(v.state_dim))))
    core.rotor_thrust(THRUST, cdr.float64_array2(2.0, 2.0))  # untagged
    flushes = []
    flush = core.writer.flush
    core.writer.flush = lambda: (flushes.append(core.writer.messages_written), flush())[1]  # type: ignore[method-assign]
    core.diagnostics(DIAG, _diagnostics(0))  # the restarted sim's first report
    assert core.jumps == 0
    _step(core, 0)  # its state 0
    core.finish()
    core.writer.close()
    messages, marks, _ = _read(tmp_path / "run.mcap")
    assert [t for topic, t in messages if topic == odom] == [k * 10 * MS for k in range(101)]
    assert [t for topic, t in messages if topic == THRUST] == [1000 * MS]
    assert [t for topic, t in messages if topic == DIAG] == [1000 * MS]
    assert core.jumps == 1 and marks["time_jump"]["to_ns"] == "0" and "time_jump.2" not in marks
    assert flushes == [int(marks["time_jump"]["message_index"])]  # the chunk closed at the jump
