"""``birotor eval`` on bad runs: malformed messages, a damaged end of file, bad run metadata, holes
and backward stamps in the states, nothing to evaluate, a bad ``--plots`` directory, figure names
that collide, damage reported as truncation, and a pipe for a file.

Every damaged file is built here from a 1 s PD rollout flown in-process (no ROS graph): the
messages of :func:`runlog.rollout.write_trajectory`, written step by step by :func:`_write`, whose
hooks change one message, the state stamps, the run record's raw values or add ``time_jump`` marks.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_helpers import top_level_records
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64, Float64MultiArray

from birotor.cli import main
from birotor.commands.evaluate import plot_stems
from controller_nodes.pd import PDController
from controller_nodes.runner import Trajectory
from controller_nodes.runner import run as run_loop
from runlog import reader as reader_mod
from runlog.metadata import run_metadata
from runlog.metrics import evaluate
from runlog.reader import RecordScanner, read_run
from runlog.recover import recover
from runlog.writer import GRAPH_WRITER_QOS, RUN_RECORD, RunWriter, encode_metadata
from sim_node import ros_messages as rm
from sim_node.params import VehicleParams

NO_TAIL = VehicleParams.no_tail()
TAIL = VehicleParams.with_tail()
START = (1.5, -0.5)
STEP_NS = 10_000_000
N = 101  # states of the 1 s rollout: t = 0 ... 1.00 s

Edit = Callable[[str, int, Any], Any]  # (topic relative to the namespace, step, message) -> message, or None: dropped


@pytest.fixture(scope="module")
def trajs() -> dict[bool, Trajectory]:
    out = {}
    for tail in (False, True):
        vehicle = VehicleParams.for_tail(tail)
        start = np.zeros(vehicle.state_dim)
        start[:2] = START
        out[tail] = run_loop(PDController(vehicle), start, duration=1.0)
    return out


def _write(path: Path, traj: Trajectory, *, raw: dict[str, str] | None = None, edit: Edit | None = None,
           stamps: list[int] | None = None, jumps: dict[int, tuple[int, int]] | None = None,
           log_offset_ns: int = 0) -> Path:
    """A run file as ``birotor rollout`` writes it: per step k the clock, state, rotor thrust and odom
    at t_k, then the command answering state k. ``stamps``: the step of each state written, in file
    order (default 0 ... N-1); ``jumps``: before the i-th, a ``time_jump`` record (from_ns, to_ns) as
    the recorder writes it; ``raw``: run record values replaced by this JSON text (any text at all);
    ``log_offset_ns``: added to every log_time (a recorder on wall time), the stamps kept."""
    vehicle = traj.vehicle
    n = len(traj.times)
    md = encode_metadata(run_metadata(vehicle, {"type": "pd"}, traj.states[0], duration=1.0))
    md.update(raw or {})
    edit = edit or (lambda _topic, _k, msg: msg)
    jumps = jumps or {}
    with RunWriter(path, None) as w:
        w.add_metadata_record(RUN_RECORD, md)  # first after the header, as RunWriter writes it
        for topic, msgtype in rm.topics_for(vehicle).items():
            w.add_channel(topic, msgtype, [GRAPH_WRITER_QOS])

        def put(rel: str, k: int, msg: Any, t: int) -> None:
            msg = edit(rel, k, msg)
            if msg is not None:
                w.write(rm.CLOCK_TOPIC if rel == "clock" else rm.topic_name(rel), serialize_message(msg),
                        t + log_offset_ns)

        for i, k in enumerate(stamps if stamps is not None else range(n)):
            if i in jumps:
                w.flush()
                w.add_metadata_record("time_jump" if i == min(jumps) else f"time_jump.{len(jumps)}", {
                    "from_ns": str(jumps[i][0]), "to_ns": str(jumps[i][1]), "jump": "1", "message_index": "0"})
            t = k * STEP_NS
            put("clock", k, rm.clock_msg(t), t)
            put("state", k, rm.state_msg(vehicle, t, traj.states[k], traj.forces[k]), t)
            put("rotor_thrust", k, rm.rotor_thrust_msg(traj.rotor_thrust[k], t), t)
            put("odom", k, rm.odom_msg(vehicle, t, traj.states[k]), t)
            if k + 1 < n:
                put("cmd/thrust", k, rm.thrust_cmd_msg(traj.commands[k + 1]), t)
                if vehicle.tail:
                    put("cmd/tail_torque", k, rm.tail_cmd_msg(traj.commands[k + 1][2]), t)
    return path


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory, trajs: dict[bool, Trajectory]) -> Path:
    return _write(tmp_path_factory.mktemp("good") / "good.mcap", trajs[False])


def _eval_json(capsys: pytest.CaptureFixture[str], *paths: Path) -> tuple[int, list[dict[str, Any]], str]:
    rc = main(["eval", "--json", *map(str, paths)])
    captured = capsys.readouterr()
    return rc, [json.loads(line) for line in captured.out.splitlines()], captured.err


def _patched(src: Path, dst: Path, offset: int, patch: bytes = b"\xde\xad\xbe\xef" * 2) -> Path:
    data = bytearray(src.read_bytes())
    data[offset:offset + len(patch)] = patch
    dst.write_bytes(bytes(data))
    return dst


# --- 1. one malformed command, rotor or tail message ------------------------------------------------
@pytest.mark.parametrize(("tail", "topic", "bad", "error"), [
    (False, "cmd/thrust", Float64MultiArray(data=[math.nan, 2.0]), "non-finite value: [nan, 2.0]"),
    (False, "cmd/thrust", Float64MultiArray(data=[1.0, 2.0, 3.0]), "must hold 2 values [f_l, f_r], got 3"),
    (False, "rotor_thrust", Float64MultiArray(data=[]), "must hold 2 values [f_l, f_r], got 0"),
    (True, "cmd/tail_torque", Float64(data=math.nan), "tail torque is not finite: nan"),
], ids=["thrust_nan", "thrust_3_values", "rotor_empty", "tail_nan"])
def test_a_malformed_message_is_skipped_counted_and_the_run_evaluated(
        tmp_path: Path, trajs: dict[bool, Trajectory], capsys: pytest.CaptureFixture[str], tail: bool, topic: str,
        bad: Any, error: str) -> None:
    """Was: IndexError (the time was kept, the value not). Rejected commands are recorded on purpose
    (evidence): the run evaluates, the message is left out and counted."""
    traj = trajs[tail]
    path = _write(tmp_path / "bad.mcap", traj, edit=lambda rel, k, msg: bad if (rel, k) == (topic, 50) else msg)
    run = read_run(path)
    series = {"cmd/thrust": run.cmd_thrust, "rotor_thrust": run.rotor_thrust, "cmd/tail_torque": run.cmd_tail}[topic]
    good = read_run(_write(tmp_path / "good.mcap", traj))
    want = {"cmd/thrust": good.cmd_thrust, "rotor_thrust": good.rotor_thrust, "cmd/tail_torque": good.cmd_tail}[topic]
    keep = want.t_ns != 50 * STEP_NS
    np.testing.assert_array_equal(series.t_ns, want.t_ns[keep])  # times and values still in step
    np.testing.assert_array_equal(series.values, want.values[keep])
    assert f"1 message(s) of '{topic}' skipped: ValueError: " in " ".join(run.problems) and error in " ".join(
        run.problems)
    assert not run.partial
    rc, (result,), err = _eval_json(capsys, path)
    assert rc == 0 and err == "" and result["total_reward"] is not None and result["steps"] == N - 1


# --- 2. a damaged end: the closing magic, the footer, the summary --------------------------------------
def _footer(path: Path) -> int:
    return path.stat().st_size - 8 - 29


@pytest.mark.parametrize("damage", ["cut_0_of_8", "cut_3_of_8", "cut_7_of_8", "footer", "footer_length", "summary"])
def test_a_damaged_end_of_file_is_reported_and_recover_repairs_it(
        good: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], damage: str) -> None:
    """Was: reported intact (partial false, no problem) though the mcap library rejects the file.
    Every message is still read: not partial, but the damage is said, with `birotor recover`."""
    data = good.read_bytes()
    bad = tmp_path / "bad.mcap"
    if damage.startswith("cut_"):
        bad.write_bytes(data[: len(data) - 8 + int(damage.split("_")[1])])
        expected = "the file ends inside its closing magic bytes"
    elif damage == "footer":  # its summary start and summary offset start
        _patched(good, bad, _footer(good) + 9 + 4)
        expected = f"damaged footer at byte {_footer(good)}: its summary offsets"
    elif damage == "footer_length":
        _patched(good, bad, _footer(good) + 1, (25).to_bytes(8, "little"))
        expected = f"damaged footer at byte {_footer(good)}: its length is 25 bytes, not 20"
    else:
        stats = next(r for r in top_level_records(good) if r[1] == Opcode.STATISTICS)
        _patched(good, bad, stats[0] + 9 + 8)  # its counts: it still parses, only the summary CRC tells
        expected = "damaged summary section"
    with open(bad, "rb") as f:  # what the mcap library makes of it
        if damage == "summary":  # reads garbage: it does not check the CRC
            with open(good, "rb") as g:
                assert make_reader(f).get_summary().statistics != make_reader(g).get_summary().statistics
        elif damage != "footer_length":  # (which it takes as it is)
            with pytest.raises((McapError, OSError, ValueError)):
                make_reader(f).get_summary()
    scanner = RecordScanner(bad)
    assert sum(1 for _ in scanner) and not scanner.complete and scanner.data_intact

    run = read_run(bad)
    assert run.problems[0].startswith(f"damaged file end: {expected}") and "`birotor recover`" in run.problems[0]
    assert not run.partial and run.messages_read == read_run(good).messages_read
    rc, (result,), _ = _eval_json(capsys, bad)
    assert rc == 0 and result["total_reward"] == evaluate(read_run(good))["total_reward"]

    fixed = tmp_path / "fixed.mcap"
    report = recover(bad, fixed)
    # (recover's scan takes a record whose fields do not fill its length as damage, before it is read)
    assert not report.complete_source and (expected if damage != "footer_length" else f"at byte {_footer(good)}: "
                                           "its fields take 20 of the 25 bytes") in (report.damage or "")
    with open(fixed, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == report.messages
    copy = read_run(fixed)
    assert not copy.partial and copy.problems == [f"recovered from a damaged file ({report.damage})"]
    np.testing.assert_array_equal(copy.state.values, read_run(good).state.values)


def test_an_intact_file_is_complete(good: Path) -> None:
    scanner = RecordScanner(good)
    assert sum(1 for _ in scanner) and scanner.complete and scanner.damage is None
    assert read_run(good).problems == []


# --- 8. damage that is not the file's end ---------------------------------------------------------------
def test_a_length_running_past_the_end_of_a_file_that_goes_on_is_damage_not_truncation(
        good: Path, tmp_path: Path) -> None:
    """Was: "the file ends inside a record at byte X" of a file that goes on to its footer."""
    chunks = [r for r in top_level_records(good) if r[1] == Opcode.CHUNK]
    index = next(r for r in top_level_records(good) if r[0] > chunks[-1][0] and r[1] == Opcode.MESSAGE_INDEX)
    bad = _patched(good, tmp_path / "bad.mcap", index[0] + 3)  # its length field
    run = read_run(bad)
    assert run.problems[0].startswith(f"partial file: damaged record at byte {index[0]}: its length (")
    assert "yet the file goes on to its footer (it is not cut short)" in run.problems[0]
    assert "ends inside" not in run.problems[0]
    cut = tmp_path / "cut.mcap"  # a file that really is cut inside a record still says so
    cut.write_bytes(good.read_bytes()[: chunks[-1][0] + 20])
    assert f"the file ends inside a record at byte {chunks[-1][0]} of " in read_run(cut).problems[0]


# --- 3. bad run metadata --------------------------------------------------------------------------------
VEHICLE_NO_MASS = json.dumps({k: v for k, v in NO_TAIL.to_dict().items() if k != "body_mass"})


@pytest.mark.parametrize(("key", "text", "problem"), [
    ("goal", "[NaN, 0]", "goal is [NaN, 0], not [g_x, g_y] (two finite numbers): the goal is taken as (0, 0)"),
    ("goal", '["a", "b"]', 'goal is ["a", "b"], not [g_x, g_y]'),
    ("goal", '"origin"', 'goal is "origin", not [g_x, g_y]'),
    ("goal", "[1, 2, 3]", "goal is [1, 2, 3], not [g_x, g_y]"),
    ("start", '"x"', 'start is "x", not a state vector (6 finite numbers): not used, the start shown is the first'),
    ("start", "[2.0]", "start is [2.0], not a state vector"),
    ("duration", '"long"', 'duration is "long", not a positive number of seconds'),
    ("duration", "-5", "duration is -5, not a positive number of seconds"),
    ("sim_config", '"fast"', 'sim_config is "fast", not an object of simulator settings: the control step is taken '
                             "as the median step of the state stamps, 0.01 s"),
    ("sim_config", '{"dt": 0}', "sim_config.dt is 0, not a positive number of seconds: the control step is taken"),
    ("controller", '"pd"', 'controller is "pd", not a controller description'),
    ("controller", "[1]", "controller is [1], not a controller description"),
    ("vehicle", "{not json", 'vehicle is not JSON ("{not json"), not an object of vehicle parameters: the vehicle is '
                             "inferred from the state's joint names, with default parameters"),
    ("vehicle", VEHICLE_NO_MASS, "vehicle lacks body_mass: the no-tail vehicle's default is used (body_mass = 0.8)"),
    ("vehicle", json.dumps(dict(NO_TAIL.to_dict(), body_mass=math.nan)),
     "vehicle: body_mass must be a positive finite number, got nan: the vehicle is inferred"),
])
def test_a_bad_run_record_field_is_named_with_what_is_used_instead(
        good: Path, tmp_path: Path, trajs: dict[bool, Trajectory], capsys: pytest.CaptureFixture[str], key: str,
        text: str, problem: str) -> None:
    """Was: a traceback (a NaN or text goal) or the default used silently. Here each default is the
    run's own value, so the figures are the good run's."""
    path = _write(tmp_path / "md.mcap", trajs[False], raw={key: text})
    rc, (result,), err = _eval_json(capsys, path)
    assert rc == 0 and err == ""
    lines = [p for p in result["problems"] if p.startswith("run metadata")]
    assert len(lines) == 1 and lines[0].startswith(f"run metadata: {problem}"), result["problems"]
    expected = evaluate(read_run(good))
    for figure in ("total_reward", "settling_time_x", "settling_time", "steps", "duration"):
        assert result[figure] == expected[figure], figure
    assert result["controller"] == ("unknown" if key == "controller" else "pd")


@pytest.mark.parametrize("text", ["null", '"forever"', "Infinity", "1e308"])
def test_an_open_duration_is_forever_not_a_shortfall(tmp_path: Path, trajs: dict[bool, Trajectory],
                                                     text: str) -> None:
    """birotor writes null for a run flown until stopped (encode_metadata refuses Infinity, fly a
    duration over what sim time can count): "forever", Infinity and beyond 1e9 s read the same. None
    of them is printed as a duration the run fell short of (was: "of the 1e+308 s")."""
    from sim_node.lockstep import MAX_DURATION_S

    assert reader_mod.MAX_DURATION_S == MAX_DURATION_S
    run = read_run(_write(tmp_path / "open.mcap", trajs[False], raw={"duration": text}, stamps=list(range(50))))
    assert run.problems == [] and not run.partial


# --- 4. holes, duplicates and backward stamps in the states ------------------------------------------------
def test_dropped_states_are_a_hole_and_make_the_run_partial(tmp_path: Path, trajs: dict[bool, Trajectory]) -> None:
    path = _write(tmp_path / "drop.mcap", trajs[False], stamps=[k for k in range(N) if not 40 <= k < 50])
    run = read_run(path)
    assert run.partial and run.problems == [
        "states missing: 1 hole(s) of more than 1.5 control steps (0.01 s) between state stamps, about 10 state(s) "
        "missing: 0.39-0.50 s"]


def test_a_duplicated_state_is_reported(tmp_path: Path, trajs: dict[bool, Trajectory]) -> None:
    path = _write(tmp_path / "dup.mcap", trajs[False], stamps=[*range(51), *range(50, N)])
    run = read_run(path)
    assert not run.partial and run.problems == ["1 state stamp(s) recorded more than once: 0.50 s"]


@pytest.mark.parametrize(("stamp", "expected"), [
    (100_000_000, ["states missing: 2 hole(s) of more than 1.5 control steps (0.01 s) between state stamps, about "
                   "99999900 state(s) missing: 0.49-0.51 s, 1.00-1000000.00 s",
                   "1 state(s) stamped earlier than the state before them in the file, with no time_jump record to "
                   "explain it: 0.51 s after 1000000.00 s; the states are evaluated in stamp order"]),
    (0, ["states missing: 1 hole(s) of more than 1.5 control steps (0.01 s) between state stamps, about 1 state(s) "
         "missing: 0.49-0.51 s",
         "1 state stamp(s) recorded more than once: 0.00 s",
         "1 state(s) stamped earlier than the state before them in the file, with no time_jump record to explain it: "
         "0.00 s after 0.49 s; the states are evaluated in stamp order"]),
], ids=["at_1e6_s", "at_0"])
def test_a_state_stamped_out_of_order_is_reported(tmp_path: Path, trajs: dict[bool, Trajectory], stamp: int,
                                                  expected: list[str]) -> None:
    """One state (of step 50) stamped 1e6 s, or 0, in the middle of the run."""
    def restamp(rel: str, k: int, msg: Any) -> Any:
        if rel == "state" and k == 50:
            msg.header.stamp = rm.time_msg(stamp * STEP_NS)
        return msg

    run = read_run(_write(tmp_path / "stamp.mcap", trajs[False], edit=restamp))
    problems = [p for p in run.problems if not p.startswith("1 step(s) before the first command")]
    # (the restamped state's log_time is its old stamp: said too)
    assert f"1 state message(s) logged at another time than their header stamp (by up to {abs(stamp - 50) / 100:.3g} " \
           "s; log_time should be sim time" in problems.pop(1)
    assert run.partial and problems == expected


def test_marked_time_jumps_evaluate_the_last_run_and_unmarked_ones_are_reported(
        good: Path, tmp_path: Path, trajs: dict[bool, Trajectory]) -> None:
    """The recorder marks a jump back of sim time (a reset, a restarted simulator) with time_jump records:
    the last run of the simulator is evaluated, said so, and no duplicate or backward stamp reported (was:
    both runs merged by stamp, steps and total_reward of neither, no word: a ROS user's walkthrough,
    2026-12-22); the same file without the marks is reported."""
    stamps = [*range(60), *range(N)]  # 0 ... 0.59 s, then the simulator restarted: 0 ... 1.00 s
    marked = _write(tmp_path / "marked.mcap", trajs[False], stamps=stamps, jumps={60: (59 * STEP_NS, 0)})
    unmarked = _write(tmp_path / "unmarked.mcap", trajs[False], stamps=stamps)
    run = read_run(marked)
    assert run.problems == ["the file holds 2 runs of the simulator (the recorder marked the jumps back of sim time: "
                            "a reset or a restarted simulator); only the last is evaluated, 101 of the file's 161 "
                            "states"] and not run.partial
    np.testing.assert_array_equal(run.state.t_ns, np.arange(N) * STEP_NS)
    alone, last = evaluate(read_run(good)), evaluate(run)
    for key in ("total_reward", "steps", "settling_time_x", "steady_state_error", "duration"):
        assert last[key] == alone[key], key
    assert len(run.cmd_thrust) == N - 1
    problems = read_run(unmarked).problems
    assert problems[0].startswith("60 state stamp(s) recorded more than once: 0.00 s, 0.01 s, 0.02 s, ...")
    assert problems[1].startswith("1 state(s) stamped earlier than the state before them in the file, with no "
                                  "time_jump record to explain it: 0.00 s after 0.59 s")
    copy = tmp_path / "copy.mcap"  # recover writes the marks elsewhere among the chunks: matched by their times
    recover(marked, copy)
    assert read_run(copy).problems == run.problems


def test_a_hole_a_recovery_already_reports_is_not_reported_again(good: Path, tmp_path: Path) -> None:
    traj = run_loop(PDController(NO_TAIL), np.array([*START, 0, 0, 0, 0]), duration=3.0)
    long = _write(tmp_path / "long.mcap", traj, raw={"duration": "3.0"})
    chunks = [r for r in top_level_records(long) if r[1] == Opcode.CHUNK]
    bad = _patched(long, tmp_path / "bad.mcap", chunks[1][0] + chunks[1][2] // 2)
    fixed = tmp_path / "fixed.mcap"
    report = recover(bad, fixed)
    run = read_run(fixed)
    assert run.partial and run.problems[0] == f"recovered from a damaged file ({report.damage})"
    assert not any(p.startswith("states missing") for p in run.problems), run.problems


# --- 5. nothing to evaluate -------------------------------------------------------------------------------
def _foreign(path: Path) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="someone else")
        schema = w.register_schema("Foo", "jsonschema", b"{}")
        channel = w.register_channel("/foo", "json", schema)
        for k in range(10):
            w.add_message(channel, log_time=k, data=b"{}", publish_time=k)
        w.finish()
    return path


def test_a_run_with_nothing_to_evaluate_fails_and_the_others_are_still_evaluated(
        good: Path, tmp_path: Path, trajs: dict[bool, Trajectory], capsys: pytest.CaptureFixture[str]) -> None:
    """Was: exit 0 with a column of dashes. The bad runs are still listed (their problems say why)."""
    header_only = tmp_path / "header_only.mcap"
    with RunWriter(header_only, run_metadata(NO_TAIL, {"type": "pd"}, np.zeros(6), duration=1.0)):
        pass
    before_chunk = tmp_path / "before_chunk.mcap"
    first_chunk = next(r for r in top_level_records(good) if r[1] == Opcode.CHUNK)
    before_chunk.write_bytes(good.read_bytes()[: first_chunk[0] + 30])

    def nan_state(rel: str, k: int, msg: Any) -> Any:
        if rel == "state":
            msg.position[0] = math.nan
        return msg

    all_nan = _write(tmp_path / "all_nan.mcap", trajs[False], edit=nan_state)
    bad = [header_only, before_chunk, _foreign(tmp_path / "foreign.mcap"), all_nan]
    rc, results, err = _eval_json(capsys, good, *bad)
    assert rc == 1 and [r["file"] for r in results] == [str(p) for p in (good, *bad)]
    assert results[0]["total_reward"] is not None
    for path, result in zip(bad, results[1:], strict=True):
        assert f"birotor eval: error: {path}: nothing to evaluate" in err
        assert "no state samples: nothing to evaluate" in result["problems"]
    nan_problems = results[4]["problems"]
    assert not any("stopped early" in p for p in nan_problems), nan_problems  # was: "(... the file is complete)"
    assert any(p.startswith(f"{N} message(s) of 'state' skipped") for p in nan_problems)
    assert main(["eval", str(good), str(all_nan)]) == 1  # the table too
    out = capsys.readouterr().out
    assert "all_nan.mcap: no state samples" in out and "good.mcap" in out.splitlines()[0]


def test_a_damaged_header_is_called_damaged(good: Path, tmp_path: Path) -> None:
    bad = _patched(good, tmp_path / "bad.mcap", 8 + 9, b"\xff\xff\xff\x7f")  # the profile's length
    problems = read_run(bad).problems
    assert "the header record is damaged or missing: the file's profile is unknown" in problems
    assert not any(p.startswith("header profile is") for p in problems)  # was: "header profile is ''"
    assert read_run(_foreign(tmp_path / "foreign.mcap")).problems[0] == "header profile is '', expected 'ros2'"


# --- 6. and 7. --plots ----------------------------------------------------------------------------------
@pytest.mark.parametrize("where", ["a_file", "under_a_file", "proc"])
def test_a_bad_plots_directory_is_one_error_naming_the_option(
        good: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], where: str) -> None:
    """Was: blamed on each run in turn ("run.mcap: [Errno 17] File exists"), its metrics not printed."""
    (tmp_path / "afile").write_text("x")
    plots = {"a_file": tmp_path / "afile", "under_a_file": tmp_path / "afile" / "sub",
             "proc": Path("/proc/birotor_eval_plots")}[where]
    assert main(["eval", "--plots", str(plots), str(good), str(good)]) == 1
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1
    assert captured.err.startswith(f"birotor eval: error: --plots {plots}: ")
    assert str(good) not in captured.err


def test_a_run_whose_figures_fail_keeps_its_metrics(good: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    import runlog.plots

    def failing(run: Any, out_dir: Any, stem: str | None = None, metrics: Any = None) -> list[Path]:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(runlog.plots, "plot_run", failing)
    rc = main(["eval", "--json", "--plots", str(tmp_path / "plots"), str(good)])
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert rc == 1 and result["total_reward"] is not None and result["plots"] == []
    assert "its figures could not be written to --plots" in captured.err and "No space left" in captured.err


def test_figure_names_never_collide(good: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Was: d1/a/run.mcap and d3/a_run.mcap both wrote a_run_*.png (the first run's were overwritten)
    and the JSON listed the same paths for both."""
    runs = []
    for rel in ("d1/a/run.mcap", "d2/run.mcap", "d3/a_run.mcap"):
        (tmp_path / rel).parent.mkdir(parents=True)
        (tmp_path / rel).write_bytes(good.read_bytes())
        runs.append(tmp_path / rel)
    assert plot_stems(runs) == ["a_run", "d2_run", "a_run_2"]
    assert plot_stems([runs[1], runs[1]]) == ["run", "run_2"]  # the same file twice
    unique = [Path("exp1/pd.mcap"), Path("exp2/pd.mcap"), Path("pd_2.mcap")]  # no collision: as before
    assert plot_stems(unique) == ["exp1_pd", "exp2_pd", "pd_2"]
    # a suffix another run has as its own name is not taken
    assert plot_stems([Path("d1/a/x.mcap"), Path("d2/x.mcap"), Path("d3/a_x.mcap"), Path("a_x_2.mcap")]) == [
        "a_x", "d2_x", "a_x_3", "a_x_2"]
    rc, results, _ = _eval_json(capsys, "--plots", tmp_path / "col", *runs[::2])
    assert rc == 0
    plots = [p for r in results for p in r["plots"]]
    assert len(set(plots)) == len(plots) == 6 and all(Path(p).stat().st_size > 1000 for p in plots)


# --- 9. a pipe or a directory for a run file --------------------------------------------------------------------
@pytest.mark.timeout(30)
def test_a_pipe_or_a_directory_is_a_clear_error(good: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """Was: "[Errno 22] Invalid argument" (`cat run.mcap | birotor eval /dev/stdin`); a FIFO with no
    writer is refused without being opened (opening it would block)."""
    fifo = tmp_path / "fifo.mcap"
    os.mkfifo(fifo)
    assert main(["eval", str(fifo), str(tmp_path), str(good)]) == 1
    captured = capsys.readouterr()
    assert f"{fifo}: not a regular file (a pipe or a device?): a run file is read by seeking" in captured.err
    assert f"{tmp_path}: a folder with no .mcap file in it" in captured.err  # (a FIFO is not one)
    assert "good.mcap" in captured.out


def test_an_unexpected_error_in_one_run_is_reported_and_the_others_evaluated(
        good: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    import runlog.metrics

    real = runlog.metrics.evaluate
    calls: list[int] = []

    def flaky(run: Any) -> dict[str, Any]:
        calls.append(0)
        if len(calls) == 1:
            raise IndexError("index 199 is out of bounds")
        return real(run)

    monkeypatch.setattr(runlog.metrics, "evaluate", flaky)
    rc, results, err = _eval_json(capsys, good, good)
    assert rc == 1 and len(results) == 2 and results[0]["error"].startswith("could not be evaluated (IndexError")
    assert "could not be evaluated (IndexError: index 199 is out of bounds); this is a bug in birotor eval" in err
    assert "Traceback (most recent call last)" in err and "in flaky" in err  # where the bug is, for its report


# --- 8. lost states, short runs and runs that left the box (the 2026-12-22 analyst's walkthrough) --------
@pytest.fixture(scope="module")
def three_s(trajs: dict[bool, Trajectory]) -> Trajectory:
    return run_loop(PDController(NO_TAIL), np.array([*START, 0, 0, 0, 0]), duration=3.0)


def test_a_lost_start_counts_from_the_run_record_start(tmp_path: Path, three_s: Trajectory) -> None:
    """Was: the figures counted from the first state recorded, its offset the band (0.54 s for a 1.25 s run)."""
    intact = evaluate(read_run(_write(tmp_path / "intact.mcap", three_s, raw={"duration": "3.0"})))
    assert intact["settling_time_x"] is not None and intact["settling_time_x"] > 0.5
    lost = evaluate(read_run(_write(tmp_path / "lost.mcap", three_s, raw={"duration": "3.0"},
                                    stamps=list(range(40, 301)))))
    for key in ("settling_time_x", "settling_time", "start", "duration", "steady_state_error"):
        assert lost[key] == intact[key], key
    assert "the first state recorded is at 0.40 s: the figures count from the run's start at 0 s, from the run " \
           "record's start state" in lost["problems"]
    assert any(p.startswith("total_reward sums the 260 step(s) recorded") for p in lost["problems"])
    # without a start in the run record: from the first state recorded, said so
    bare = evaluate(read_run(_write(tmp_path / "bare.mcap", three_s, raw={"duration": "3.0", "start": "null"},
                                    stamps=list(range(40, 301)))))
    assert bare["start"] == [float(v) for v in three_s.states[40]]
    assert any("has no usable start state: the figures count from that state" in p for p in bare["problems"])


def test_a_settling_time_inside_a_hole_is_unknown(tmp_path: Path, three_s: Trajectory,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """Was: the first state after the hole (2 s for a 1.25 s run)."""
    intact = evaluate(read_run(_write(tmp_path / "intact.mcap", three_s, raw={"duration": "3.0"})))
    k = round(intact["settling_time_x"] / 0.01)
    holed = _write(tmp_path / "holed.mcap", three_s, raw={"duration": "3.0"},
                   stamps=[i for i in range(301) if not k - 20 <= i < k + 20])
    result = evaluate(read_run(holed))
    assert result["settling_time_x"] is None
    assert f"settling_time_x is unknown: p_x entered its band between {(k - 21) / 100:.2f} s and " \
           f"{(k + 20) / 100:.2f} s, where no state was recorded" in result["problems"]
    assert "1 step(s) after a hole in the states left out of total_reward" in result["problems"]
    # a hole away from the settling instant changes nothing of it
    early = evaluate(read_run(_write(tmp_path / "early.mcap", three_s, raw={"duration": "3.0"},
                                     stamps=[i for i in range(301) if not 10 <= i < 30])))
    assert early["settling_time_x"] == intact["settling_time_x"]
    assert main(["eval", "--plots", str(tmp_path / "plots"), str(holed)]) == 0  # figures drawn across it
    assert len(list((tmp_path / "plots").glob("holed_*.png"))) == 3
    capsys.readouterr()


def test_no_steady_state_for_a_run_that_left_the_box_or_is_too_short(tmp_path: Path,
                                                                     trajs: dict[bool, Trajectory]) -> None:
    """Was: "steady-state p_x (last 0.5 s) 3.684" for a run that left the box; all of a 0.2 s run's samples."""
    def leave(rel: str, k: int, msg: Any) -> Any:
        if rel == "state" and k == N - 1:
            msg.position[1] = -20.0
        return msg

    left = evaluate(read_run(_write(tmp_path / "left.mcap", trajs[False], edit=leave)))
    assert left["terminated"] and left["steady_state_error"] is None
    assert "the vehicle left the box: no steady state" in left["problems"]
    short = run_loop(PDController(NO_TAIL), np.array([*START, 0, 0, 0, 0]), duration=0.2)
    result = evaluate(read_run(_write(tmp_path / "short.mcap", short, raw={"duration": "0.2"})))
    assert result["steady_state_error"] is None and result["total_reward"] is not None
    assert "the run lasted 0.20 s, less than the 0.5 s window of the steady state: none given" in result["problems"]


def test_log_times_off_sim_time_are_reported_and_score_no_reward(tmp_path: Path, trajs: dict[bool, Trajectory]) -> None:
    """Was: total_reward 0.0 (nothing paired) with no word on the clock (a recorder on wall time)."""
    result = evaluate(read_run(_write(tmp_path / "wall.mcap", trajs[False], log_offset_ns=1_700_000_000 * 10**9)))
    assert result["total_reward"] is None
    assert any(p.startswith(f"{N} state message(s) logged at another time than their header stamp (by up to 1.7e+09 s")
               for p in result["problems"]), result["problems"]


def test_eval_takes_folders_and_gives_one_json_object_per_input(good: Path, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """Was: a folder refused, and no object for an input that could not be read (the lines out of step)."""
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "b.mcap").write_bytes(good.read_bytes())
    (bag / "a.mcap").write_bytes(good.read_bytes())
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    empty_dir = tmp_path / "nothing"
    empty_dir.mkdir()
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    rc, results, err = _eval_json(capsys, good, tmp_path / "missing.mcap", bag, empty, empty_dir)
    assert rc == 1
    assert [r["file"] for r in results] == [str(good), str(tmp_path / "missing.mcap"), str(bag / "a.mcap"),
                                            str(bag / "b.mcap"), str(empty), str(empty_dir)]
    assert [r.get("error") for r in results] == [None, "no such file", None, None, "an empty file (0 bytes), not a run",
                                                 "a folder with no .mcap file in it"]
    assert f"birotor eval: error: {empty_dir}: a folder with no .mcap file in it" in err


def test_a_file_name_that_is_not_utf8_gets_its_figures(good: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """Was: a traceback from matplotlib (a lone surrogate in the title) and no figures."""
    name = tmp_path / os.fsdecode(b"lat\xe9.mcap")
    name.write_bytes(good.read_bytes())
    assert main(["eval", "--plots", str(tmp_path / "plots"), str(name)]) == 0  # (capsys: a strict UTF-8 stdout)
    assert len(list((tmp_path / "plots").glob("lat*_states.png"))) == 1
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and "lat\ufffd.mcap" in captured.out


def test_a_late_message_of_the_previous_run_is_not_a_new_run() -> None:
    """The review of 2026-12-22: a command of the previous run logged after the new run's first one made
    a second jump back, and the cut there dropped the new run's first command."""
    from runlog.reader import _run_starts

    t = (np.array([5.98, 5.99, 0.0, 6.00, 0.01, 0.02]) * 1e9).astype(np.int64)
    assert _run_starts(t, [(5_990_000_000, 0)], 0.01) == [2]
    assert _run_starts(t, [], 0.01) == []  # no mark: nothing is cut


def test_figures_leave_holes_blank() -> None:
    """No line is drawn across states that were not recorded: a NaN row inside each hole."""
    from runlog.plots import _broken_at_holes

    t = np.array([0.0, 0.01, 0.02, 0.5, 0.51])
    x = np.arange(10.0).reshape(5, 2)
    tb, xb = _broken_at_holes(t, x, 0.015)
    assert np.isnan(tb[3]) and np.all(np.isnan(xb[3])) and len(tb) == 6
    np.testing.assert_array_equal(np.delete(xb, 3, axis=0), x)
