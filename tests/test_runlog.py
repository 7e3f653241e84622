"""Run files: message mapping, schemas, writer, reader, metrics, recovery, crash safety."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState

from runlog import metrics
from runlog.reader import RecordScanner, read_run
from runlog.recover import recover
from runlog.schemas import message_definition, type_hash
from runlog.writer import RunWriter, decode_metadata, encode_metadata
from sim_node import frames
from sim_node import ros_messages as rm
from sim_node.params import VehicleParams

ROOT = Path(__file__).resolve().parents[1]
NO_TAIL = VehicleParams.no_tail()
TAIL = VehicleParams.with_tail()


# --- message mapping ----------------------------------------------------------------------
def test_topic_table_matches_interfaces():
    assert rm.TOPICS == {
        "/clock": "rosgraph_msgs/msg/Clock",
        "/birotor/state": "sensor_msgs/msg/JointState",
        "/birotor/rotor_thrust": "std_msgs/msg/Float64MultiArray",
        "/birotor/odom": "nav_msgs/msg/Odometry",
        "/birotor/cmd/thrust": "std_msgs/msg/Float64MultiArray",
        "/birotor/cmd/tail_torque": "std_msgs/msg/Float64",
    }
    assert "/birotor/cmd/tail_torque" not in rm.topics_for(NO_TAIL)
    assert rm.topics_for(TAIL, "/other")["/other/state"] == "sensor_msgs/msg/JointState"


@pytest.mark.parametrize("vehicle", [NO_TAIL, TAIL], ids=["no_tail", "tail"])
def test_state_message_round_trip_through_cdr(vehicle):
    state = np.arange(1, vehicle.state_dim + 1) * 0.1
    forces = np.arange(len(vehicle.coordinate_names)) - 1.5
    msg = rm.state_msg(vehicle, 1_230_000_000, state, forces)
    back = deserialize_message(serialize_message(msg), JointState)
    np.testing.assert_array_equal(rm.state_from_msg(vehicle, back), state)
    np.testing.assert_array_equal(rm.effort_from_msg(vehicle, back), forces)
    assert back.header.frame_id == "world" and rm.time_to_ns(back.header.stamp) == 1_230_000_000
    assert list(back.name) == list(vehicle.coordinate_names)


def test_state_parser_errors_name_the_problem():
    msg = rm.state_msg(TAIL, 0, np.zeros(8), np.zeros(4))
    with pytest.raises(ValueError, match=r"lacks joint\(s\) \['phi'\]"):
        rm.state_from_msg(TAIL, JointState(name=["p_x", "p_y", "theta"], position=[0.0] * 3, velocity=[0.0] * 3))
    with pytest.raises(ValueError, match="do not match"):
        rm.state_from_msg(NO_TAIL, JointState(name=["p_x", "p_y", "theta"], position=[0.0] * 2, velocity=[0.0] * 3))
    msg.position[1] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        rm.state_from_msg(TAIL, msg)
    # joints in another order, and an extra one, are fine
    other = JointState(name=["theta", "x", "p_y", "p_x"], position=[0.3, 9.0, 0.2, 0.1], velocity=[3.0, 9, 2.0, 1.0])
    np.testing.assert_array_equal(rm.state_from_msg(NO_TAIL, other), [0.1, 0.2, 0.3, 1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="must have 6 values"):
        rm.state_msg(NO_TAIL, 0, np.zeros(5), np.zeros(3))
    with pytest.raises(ValueError, match="time must be >= 0"):
        rm.clock_msg(-1)


def test_command_and_thrust_parsers():
    assert rm.thrust_from_msg(rm.thrust_cmd_msg([1.0, 2.0, 0.5])).tolist() == [1.0, 2.0]
    with pytest.raises(ValueError, match="2 values"):
        rm.thrust_from_msg(rm.Float64MultiArray(data=[1.0, 2.0, 3.0]))
    with pytest.raises(ValueError, match="non-finite"):
        rm.thrust_from_msg(rm.Float64MultiArray(data=[1.0, float("inf")]))
    with pytest.raises(ValueError, match="finite"):
        rm.tail_cmd_msg(float("nan"))
    assert rm.tail_from_msg(rm.tail_cmd_msg(-0.5)) == -0.5
    with pytest.raises(ValueError, match="not finite"):
        rm.tail_from_msg(rm.Float64(data=float("nan")))


def test_odometry_uses_the_frame_mapping():
    state = np.array([1.0, 2.0, 0.6, 0.3, -0.4, 0.9])
    msg = rm.odom_msg(NO_TAIL, 5, state)
    assert (msg.header.frame_id, msg.child_frame_id) == ("world", "base_link")
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    assert (p.x, p.y, p.z) == (1.0, 0.0, 2.0)
    assert frames.quaternion_to_theta([o.x, o.y, o.z, o.w]) == pytest.approx(0.6)
    tw = msg.twist.twist
    assert frames.body_to_world_velocity(0.6, [tw.linear.x, tw.linear.y, tw.linear.z]) == pytest.approx((0.3, -0.4))
    assert frames.angular_velocity_to_planar([tw.angular.x, tw.angular.y, tw.angular.z]) == pytest.approx(0.9)


# --- schemas ------------------------------------------------------------------------------
def test_schema_is_the_rosbag2_concatenation():
    text = message_definition("sensor_msgs/msg/JointState")
    assert text.startswith("# This is a message that holds data to describe the state")
    blocks = text.split("\n" + "=" * 80 + "\n")
    assert [b.splitlines()[0] for b in blocks[1:]] == ["MSG: std_msgs/Header", "MSG: builtin_interfaces/Time"]
    odom = message_definition("nav_msgs/msg/Odometry")
    assert odom.count("MSG: ") == 9 and "MSG: geometry_msgs/Pose\n" in odom
    assert type_hash("sensor_msgs/msg/JointState").startswith("RIHS01_")
    with pytest.raises(ValueError, match=r"no \.msg definition"):
        message_definition("nope_msgs/msg/Nothing")

    from mcap_ros2._dynamic import generate_dynamic
    from rosbags.typesys import get_types_from_msg

    for msgtype in set(rm.TOPICS.values()):
        assert msgtype in generate_dynamic(msgtype, message_definition(msgtype))
        assert msgtype in get_types_from_msg(message_definition(msgtype), msgtype)


# --- writer -------------------------------------------------------------------------------
def _write_states(path: Path, vehicle: VehicleParams, steps: int, topics=("clock", "state"), metadata=None,
                  flush_interval_ns: int = 1_000_000_000) -> None:
    md = {"vehicle": vehicle.to_dict(), "goal": [0.0, 0.0], "controller": {"type": "test"}} if metadata is None else (
        metadata or None)
    with RunWriter(path, md, flush_interval_ns=flush_interval_ns) as w:
        for rel in topics:
            w.add_channel(rm.topic_name(rel), rm.CLOCK_TYPE if rel == "clock" else rm.RELATIVE_TOPICS[rel])
        for k in range(steps):
            t = k * 10_000_000
            x = np.zeros(vehicle.state_dim)
            x[0] = 2.0 * math.exp(-k / 50)
            if "clock" in topics:
                w.write("/clock", serialize_message(rm.clock_msg(t)), t)
            if "state" in topics:
                msg = rm.state_msg(vehicle, t, x, np.zeros(len(vehicle.coordinate_names)))
                w.write("/birotor/state", serialize_message(msg), t)
            if "cmd/thrust" in topics:
                w.write("/birotor/cmd/thrust", serialize_message(rm.thrust_cmd_msg([3.9, 3.9])), t)


def test_writer_layout(tmp_path):
    path = tmp_path / "w.mcap"
    _write_states(path, NO_TAIL, 250, flush_interval_ns=500_000_000)
    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        records = {m.name: m.metadata for m in reader.iter_metadata()}
    assert header.profile == "ros2" and header.library.startswith("birotor ")
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    assert {s.name for s in summary.schemas.values()} == {"rosgraph_msgs/msg/Clock", "sensor_msgs/msg/JointState"}
    for ch in summary.channels.values():
        assert ch.message_encoding == "cdr"
        qos = yaml.safe_load(ch.metadata["offered_qos_profiles"])
        assert qos[0]["reliability"] == "reliable" and qos[0]["history"] == "keep_last"
        assert ch.metadata["topic_type_hash"].startswith("RIHS01_")
    run_md = decode_metadata(records["birotor_run"])
    assert run_md["controller"] == {"type": "test"} and run_md["vehicle"]["tail"] is False
    bag = yaml.safe_load(records["rosbag2"]["serialized_metadata"])
    assert bag["version"] == 9 and bag["storage_identifier"] == "mcap" and bag["message_count"] == 500
    assert {t["topic_metadata"]["name"]: t["message_count"] for t in bag["topics_with_message_count"]} == {
        "/clock": 250, "/birotor/state": 250}
    assert bag["duration"]["nanoseconds"] == 2_490_000_000
    # A chunk is closed every 0.5 s of log time: 2.5 s of messages -> 5 chunks, each <= 0.5 s long.
    assert len(summary.chunk_indexes) == 5
    assert all(c.message_end_time - c.message_start_time < 500_000_000 for c in summary.chunk_indexes)
    # The run record is the first record after the header, so a truncated file keeps it.
    records_in_order = [type(r).__name__ for r, _ in zip(RecordScanner(path), range(2), strict=False)]
    assert records_in_order == ["Header", "Metadata"]


def test_writer_rejects_bad_input_before_losing_anything(tmp_path):
    with pytest.raises(ValueError, match="not JSON-serializable"):
        RunWriter(tmp_path / "a.mcap", {"x": object()})
    assert not (tmp_path / "a.mcap").exists()
    with RunWriter(tmp_path / "b.mcap", {"k": 1}) as w:
        w.add_channel("/clock", rm.CLOCK_TYPE)
        with pytest.raises(ValueError, match="no channel"):
            w.write("/nope", b"", 0)
        with pytest.raises(ValueError, match="integer nanoseconds"):
            w.write("/clock", serialize_message(rm.clock_msg(0)), 0.5)
        with pytest.raises(ValueError, match="absolute"):
            w.add_channel("relative", rm.CLOCK_TYPE)
        w.write("/clock", serialize_message(rm.clock_msg(0)), 0)
    assert read_run(tmp_path / "b.mcap").clock.values.tolist() == [0]
    assert encode_metadata({"a": [1, 2]}) == {"a": "[1, 2]"}


# --- reader: bad files --------------------------------------------------------------------
def test_not_mcap_and_empty_files_are_clear_errors(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_text("this is not a run file\n")
    with pytest.raises(ValueError, match="not an MCAP file"):
        read_run(bad)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match=r"an empty file \(0 bytes\), not a run"):
        read_run(empty)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(b"\x89MCA")
    with pytest.raises(ValueError, match=r"cut short inside its opening magic bytes \(4 bytes\)"):
        read_run(cut)
    with pytest.raises(OSError):
        read_run(tmp_path / "missing.mcap")


def test_missing_topic_is_a_problem_not_a_failure(tmp_path):
    path = tmp_path / "m.mcap"
    _write_states(path, NO_TAIL, 300)
    run = read_run(path)
    assert not run.partial
    assert any("missing topic /birotor/cmd/thrust" in p for p in run.problems)
    result = metrics.evaluate(run)
    assert result["total_reward"] is None and any("no thrust commands" in p for p in result["problems"])
    assert result["settling_time_x"] is not None and result["duration"] == pytest.approx(2.99)


def test_missing_metadata_record(tmp_path):
    path = tmp_path / "nometa.mcap"
    _write_states(path, NO_TAIL, 50, topics=("clock", "state", "cmd/thrust"), metadata={})
    run = read_run(path)
    assert run.metadata == {} and run.vehicle == NO_TAIL
    assert any("no 'birotor_run' metadata record" in p and "inferred" in p for p in run.problems)
    result = metrics.evaluate(run)
    assert result["total_reward"] is not None and result["controller"] == "unknown"


def test_corrupted_chunk_ends_the_read(tmp_path):
    path = tmp_path / "c.mcap"
    _write_states(path, NO_TAIL, 300)
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    target = chunks[1].chunk_start_offset + chunks[1].chunk_length - 20  # inside the 2nd chunk's payload
    data[target] ^= 0xFF
    path.write_bytes(bytes(data))
    run = read_run(path)
    assert run.partial and "damaged record" in run.problems[0]
    assert len(run.state) == 100  # exactly the first chunk (1 s of states)


def test_truncated_file_partial_and_recover(tmp_path):
    path = tmp_path / "full.mcap"
    _write_states(path, TAIL, 400, topics=("clock", "state"))
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    run = read_run(cut)
    assert run.partial and run.problems[0].startswith("partial file")
    assert run.metadata["controller"] == {"type": "test"}
    n_states = len(run.state)
    assert 0 < n_states < 400 and n_states % 100 == 0  # whole chunks of 1 s only
    result = metrics.evaluate(run)
    assert result["partial"] is True and result["duration"] == pytest.approx((n_states - 1) * 0.01)

    fixed = tmp_path / "fixed.mcap"
    report = recover(cut, fixed)
    assert report.messages == run.messages_read and not report.complete_source
    again = read_run(fixed)
    # not written (a recovered copy cannot tell them from lost ones), and the copy says it was recovered
    assert not again.partial and all(p.startswith(("no message of", "recovered from a damaged file"))
                                     for p in again.problems)
    assert any(p.startswith("recovered from a damaged file") for p in again.problems)
    np.testing.assert_array_equal(again.state.values, run.state.values)
    assert again.metadata == run.metadata and again.rosbag2["message_count"] == report.messages
    with open(fixed, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == report.messages
    src_schemas = {s.name: s.data for s in _schemas(path)}
    assert {s.name: s.data for s in _schemas(fixed)} == src_schemas
    with pytest.raises(ValueError, match="exists"):
        recover(cut, fixed)
    with pytest.raises(ValueError, match="over its source"):
        recover(cut, cut, overwrite=True)
    assert cut.read_bytes() == data[: len(data) // 2]  # the source is untouched


def _schemas(path: Path):
    with open(path, "rb") as f:
        return list(make_reader(f).get_summary().schemas.values())


# --- crash safety -------------------------------------------------------------------------
CRASH_CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from rclpy.serialization import serialize_message
    from runlog.writer import RunWriter
    from sim_node import ros_messages as rm
    from sim_node.params import VehicleParams

    v = VehicleParams.no_tail()
    kill_at = int(sys.argv[2])
    w = RunWriter(sys.argv[1], {"vehicle": v.to_dict(), "mode": "crash-test"})
    w.add_channel("/clock", rm.CLOCK_TYPE)
    w.add_channel("/birotor/state", rm.RELATIVE_TOPICS["state"])
    for k in range(10**6):
        t = k * 10_000_000
        w.write("/clock", serialize_message(rm.clock_msg(t)), t)
        w.write("/birotor/state", serialize_message(rm.state_msg(v, t, np.full(6, 0.1), np.zeros(3))), t)
        if t >= kill_at:
            print(t, flush=True)
            time.sleep(60)  # the parent SIGKILLs us here, mid-chunk
    """
)


def test_sigkill_loses_at_most_one_second_of_sim_time(tmp_path):
    path = tmp_path / "killed.mcap"
    kill_at = 3_450_000_000
    proc = subprocess.Popen(
        [sys.executable, "-c", CRASH_CHILD, str(path), str(kill_at)], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    try:
        line = proc.stdout.readline()
        assert line.strip(), "the writer process ended before reaching the kill time"
        last_written = int(line)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=30)
        proc.stdout.close()
    run = read_run(path)
    assert run.partial and run.metadata["mode"] == "crash-test"
    assert len(run.state) > 0
    lost = last_written - int(run.state.t_ns[-1])
    assert 0 <= lost <= 1_000_000_000, f"lost {lost / 1e9:.3f} s of sim time"


# --- metrics on known signals --------------------------------------------------------------
def test_settling_time_of_a_known_step():
    t = np.arange(0, 4.0001, 0.01)
    signal_ = np.where(t < 1.23, 1.0, 0.01)  # inside a 2 % band from t = 1.23 s on
    assert metrics.settling_time(t, signal_, 0.02) == pytest.approx(1.23)
    assert metrics.settling_time(t, np.ones_like(t), 0.02) is None  # never
    assert metrics.settling_time(t, np.zeros_like(t), 0.02) == 0.0
    p_x = 2.0 * np.exp(-t / 0.3)  # |p_x| <= 0.04 from t = 0.3 ln 50 on
    expected = 0.3 * math.log(50)
    assert metrics.settling_time_x(t, p_x) == pytest.approx(math.ceil(expected / 0.01) * 0.01, abs=1e-9)
    assert metrics.settling_time_x(t, p_x + 1.0, goal_x=1.0) == pytest.approx(metrics.settling_time_x(t, p_x))
    assert metrics.settling_time_x(t, np.zeros_like(t)) is None  # no initial offset
    with pytest.raises(ValueError, match="band"):
        metrics.settling_time(t, p_x, 0.0)


def test_normalized_settling_and_steady_state():
    t = np.arange(0, 5.0001, 0.01)
    pos = np.stack([3.0 * np.exp(-t), 4.0 * np.exp(-t)], axis=1)  # |p|/|p0| = exp(-t)
    assert metrics.settling_time_normalized(t, pos) == pytest.approx(math.ceil(math.log(50) / 0.01) * 0.01)
    assert metrics.settling_time_normalized(t, np.zeros((t.size, 2))) is None
    errors = np.zeros((t.size, 2))
    errors[:, 0] = np.where(t >= 4.5, 0.1, 5.0)
    sse = metrics.steady_state_error(t, errors, ("a", "b"))
    assert sse == {"a": pytest.approx(0.1), "b": 0.0}


def test_applied_command_is_zero_order_hold_of_the_previous_command():
    v = NO_TAIL
    state_t = np.array([0, 10, 20, 30, 40])
    cmd_t = np.array([0, 10, 30])  # the command computed at t = 20 is missing: the one from 10 holds
    cmd = np.array([[1.0, 1.0], [2.0, 2.0], [9.0, -1.0]])
    applied, have = metrics.applied_commands(v, state_t, cmd_t, cmd)
    assert have.all()
    np.testing.assert_array_equal(applied[:, 0], [1.0, 2.0, 2.0, v.f_max])
    assert applied[3, 1] == 0.0  # clipped like the simulator clips
    applied, have = metrics.applied_commands(v, state_t, np.array([15]), cmd[:1])
    assert have.tolist() == [False, True, True, True]  # the step ending at t = 10 had no command yet


def test_eval_json_is_valid(tmp_path):
    path = tmp_path / "j.mcap"
    _write_states(path, NO_TAIL, 120, topics=("clock", "state", "cmd/thrust"))
    out = subprocess.run([sys.executable, "-m", "birotor.cli", "eval", "--json", str(path)], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout
    result = json.loads(out)
    for key in ("settling_time_x", "settling_time", "steady_state_error", "total_reward", "terminated", "duration"):
        assert key in result


def test_a_late_message_stamped_before_the_chunk_does_not_stretch_it(tmp_path):
    """The chunk closes by its span of log time: a message stamped 9.5 s after a jump back to 0
    (a stale /diagnostics report, say) and the run's messages after it all stay in chunks < 1 s."""
    path = tmp_path / "late.mcap"
    with RunWriter(path, {"vehicle": NO_TAIL.to_dict()}) as w:
        w.add_channel("/clock", rm.CLOCK_TYPE)
        times = [k * 10_000_000 for k in range(50)] + [9_500_000_000] + [k * 10_000_000 for k in range(50, 250)]
        for t in times:
            w.write("/clock", serialize_message(rm.clock_msg(t)), t)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert all(c.message_end_time - c.message_start_time < 1_000_000_000 for c in chunks), \
        [(c.message_start_time, c.message_end_time) for c in chunks]
    assert len(chunks) >= 4  # 0-0.49 s, the late one alone, then 0.5-1.49 s and 1.5-2.49 s


def test_the_recorder_lowers_the_priority_of_every_thread_of_its_process(tmp_path: Path) -> None:
    """Linux applies niceness per thread: the DDS threads, started before the parameter is read,
    must be lowered as well (runlog.recorder_node, "Priority"). In a child: never nice the tests."""
    code = textwrap.dedent("""
        import json, os, threading
        from runlog.recorder_node import lower_priority
        done = threading.Event()
        threads = [threading.Thread(target=done.wait) for _ in range(3)]
        for t in threads:
            t.start()
        changed = lower_priority(7)
        tids = [int(t) for t in os.listdir("/proc/self/task")]
        levels = sorted({os.getpriority(os.PRIO_PROCESS, t) for t in tids})
        print(json.dumps([changed, len(tids), levels, lower_priority(7), lower_priority(0)]))
        done.set()
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    changed, threads, levels, again, off = json.loads(out.stdout.strip().splitlines()[-1])
    assert changed == threads >= 4 and levels == [7]
    assert again == 0 and off == 0  # already there; 0 leaves the priority alone
    from runlog.recorder_node import RecorderConfig

    with pytest.raises(ValueError, match="nice"):
        RecorderConfig(out=tmp_path / "x.mcap", nice=20)


def test_graph_writer_qos_is_what_the_graph_writers_offer() -> None:
    """A rollout's file states the QoS the sim node and the mux offer (birotor.ros_util.RECORDED),
    in rosbag2's spelling (runlog.writer.offered_qos, as the recorder writes it from the publishers)."""
    from birotor.ros_util import RECORDED
    from runlog.writer import GRAPH_WRITER_QOS, offered_qos

    mine = offered_qos(RECORDED)
    assert (mine["history"], mine["depth"]) == ("keep_last", 1000)  # the writer's own; discovery has neither
    assert {**mine, "history": "unknown", "depth": 0} == GRAPH_WRITER_QOS
    assert GRAPH_WRITER_QOS["reliability"] == "reliable"


def test_bench_names_the_steps_a_short_recording_lacks(tmp_path):
    """``birotor bench loop`` reports where a topic recorded fewer messages than steps + 1: the sim
    times of the missing steps (by log time, the recorder's stamp or answer tag)."""
    from rclpy.serialization import serialize_message

    from birotor.bench_loop import _missing_steps
    from runlog.writer import RunWriter
    from sim_node import ros_messages as rm
    from sim_node.params import VehicleParams

    v = VehicleParams.no_tail()
    path = tmp_path / "short.mcap"
    w = RunWriter(path, {"vehicle": v.to_dict(), "mode": "lockstep"})
    w.add_channel("/clock", rm.CLOCK_TYPE)
    w.add_channel("/birotor/state", rm.RELATIVE_TOPICS["state"])
    for k in range(11):
        t = k * 10_000_000
        if k not in (0, 7):
            w.write("/clock", serialize_message(rm.clock_msg(t)), t)
        w.write("/birotor/state", serialize_message(rm.state_msg(v, t, np.full(6, 0.1), np.zeros(3))), t)
    w.close()
    missing = _missing_steps(path, ["/clock", "/birotor/state"], 10, 0.01)
    assert missing["/birotor/state"] == []
    assert missing["/clock"] == pytest.approx([0.0, 0.07])
