"""``birotor rollout`` / ``eval`` / ``recover`` end to end; run files read by mcap_ros2 AND rosbags."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from birotor.cli import main
from controller_nodes.pd import PDController, PDGains
from controller_nodes.runner import run as run_loop
from runlog.metrics import evaluate
from runlog.reader import read_run
from sim_node import frames
from sim_node.params import VehicleParams

START = (1.5, -0.5)


@pytest.fixture(scope="module", params=[False, True], ids=["no_tail", "tail"])
def rollout(request, tmp_path_factory):
    """A 1 s PD rollout through the CLI, and the same trajectory computed here (deterministic)."""
    tail = request.param
    out = tmp_path_factory.mktemp("runs") / f"pd_{'tail' if tail else 'no_tail'}.mcap"
    argv = ["rollout", "--controller", "pd", "--duration", "1", "--start", *map(str, START), "--out", str(out)]
    assert main(argv + (["--tail"] if tail else [])) == 0
    vehicle = VehicleParams.for_tail(tail)
    start = np.zeros(vehicle.state_dim)
    start[:2] = START
    traj = run_loop(PDController(vehicle), start, duration=1.0)
    return out, traj


def test_read_back_with_mcap_ros2(rollout):
    path, traj = rollout
    run = read_run(path)
    assert not run.partial and run.problems == []
    assert run.vehicle == traj.vehicle
    np.testing.assert_array_equal(run.state.values, traj.states)
    np.testing.assert_array_equal(run.state.t_ns, np.arange(len(traj.times)) * 10_000_000)
    np.testing.assert_array_equal(run.effort.values, traj.forces)
    np.testing.assert_array_equal(run.rotor_thrust.values, traj.rotor_thrust)
    np.testing.assert_array_equal(run.cmd_thrust.values, traj.commands[1:, :2])
    np.testing.assert_array_equal(run.cmd_thrust.t_ns, run.state.t_ns[:-1])  # command k+1 logged at t_k
    if traj.vehicle.tail:
        np.testing.assert_array_equal(run.cmd_tail.values, traj.commands[1:, 2])
    assert run.clock.values.tolist() == run.state.t_ns.tolist()
    assert run.odom_count == len(traj.times)
    md = run.metadata
    assert md["controller"]["type"] == "pd" and md["mode"] == "rollout" and md["start"][:2] == list(START)
    assert md["goal"] == [0.0, 0.0] and md["sim_config"]["dt"] == 0.01 and len(md["controller_hash"]) == 64
    assert PDGains(**md["controller"]["gains"]) == PDGains.default(traj.vehicle.tail)

    # Odometry decoded straight from mcap + mcap_ros2 agrees with the state through frames.py.
    factory = DecoderFactory()
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[factory])
        assert reader.get_header().profile == "ros2"
        odoms = [m for _, _, _, m in reader.iter_decoded_messages(topics=["/birotor/odom"])]
    for k in (0, len(odoms) // 2, len(odoms) - 1):
        o = odoms[k].pose.pose
        assert (o.position.x, o.position.z) == pytest.approx(tuple(traj.states[k, :2]))
        q = [o.orientation.x, o.orientation.y, o.orientation.z, o.orientation.w]
        assert frames.quaternion_to_theta(q) == pytest.approx(traj.states[k, 2], abs=1e-12)


def test_every_message_decodes_as_rclpys_serialization_of_the_builders(rollout):
    """The rollout's messages are packed by the sim node's packers (runlog.rollout): each decodes exactly
    as rclpy's serialization of the sim_node.ros_messages builder for the same step does."""
    import importlib

    from rclpy.serialization import deserialize_message, serialize_message

    from sim_node import ros_messages as rm
    from sim_node.protocol import tag_thrust

    path, traj = rollout
    v = traj.vehicle
    step_ns = 10_000_000
    expected = {}
    for k in range(len(traj.times)):
        t = k * step_ns
        expected[("/clock", t)] = rm.clock_msg(t)
        expected[("/birotor/state", t)] = rm.state_msg(v, t, traj.states[k], traj.forces[k])
        expected[("/birotor/rotor_thrust", t)] = rm.rotor_thrust_msg(traj.rotor_thrust[k], t)
        expected[("/birotor/odom", t)] = rm.odom_msg(v, t, traj.states[k])
        if k + 1 < len(traj.times):
            expected[("/birotor/cmd/thrust", t)] = tag_thrust(rm.thrust_cmd_msg(traj.commands[k + 1]), t)  # as answered
            if v.tail:
                expected[("/birotor/cmd/tail_torque", t)] = rm.tail_cmd_msg(traj.commands[k + 1][2])
    seen = 0
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            pkg, _, name = schema.name.split("/")
            msg_type = getattr(importlib.import_module(f"{pkg}.msg"), name)
            want = expected[(channel.topic, message.log_time)]
            assert deserialize_message(message.data, msg_type) == \
                deserialize_message(serialize_message(want), msg_type), (channel.topic, message.log_time)
            seen += 1
    assert seen == len(expected)


def test_a_non_finite_trajectory_is_refused_before_the_file_is_made(rollout, tmp_path):
    from runlog.rollout import write_trajectory

    _, traj = rollout
    bad = replace(traj, states=traj.states.copy())
    bad.states[7, 2] = np.nan
    out = tmp_path / "bad.mcap"
    with pytest.raises(ValueError, match=r"trajectory state at step 7 has a non-finite value"):
        write_trajectory(out, bad, {}, dt=0.01)
    assert not out.exists()


def test_read_back_with_rosbags(rollout):
    from rosbags.highlevel import AnyReader

    path, traj = rollout
    with AnyReader([path]) as reader:  # typestore built from the file's own message definitions
        conns = {c.topic: c for c in reader.connections}
        expected = {"/clock", "/birotor/state", "/birotor/rotor_thrust", "/birotor/odom", "/birotor/cmd/thrust"}
        assert set(conns) == expected | ({"/birotor/cmd/tail_torque"} if traj.vehicle.tail else set())
        assert all(c.ext.serialization_format == "cdr" and c.ext.offered_qos_profiles for c in conns.values())
        states, cmds = [], []
        for conn, t, raw in reader.messages(connections=[conns["/birotor/state"], conns["/birotor/cmd/thrust"]]):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/birotor/state":
                assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == t
                states.append(np.concatenate([msg.position, msg.velocity, msg.effort]))
            else:
                cmds.append(msg.data)
    vehicle = traj.vehicle
    qi = [0, 1, 2, 6] if vehicle.tail else [0, 1, 2]
    vi = [3, 4, 5, 7] if vehicle.tail else [3, 4, 5]
    n_q = len(qi)
    states = np.asarray(states)
    np.testing.assert_array_equal(states[:, :n_q], traj.states[:, qi])
    np.testing.assert_array_equal(states[:, n_q: 2 * n_q], traj.states[:, vi])
    np.testing.assert_array_equal(states[:, 2 * n_q:], traj.forces)
    np.testing.assert_array_equal(np.asarray(cmds), traj.commands[1:, :2])


def test_metrics_of_the_rollout(rollout):
    path, traj = rollout
    result = evaluate(read_run(path))
    assert result["total_reward"] == pytest.approx(float(np.sum(traj.rewards)), rel=1e-12)
    assert result["duration"] == pytest.approx(1.0) and result["steps"] == 100
    assert result["terminated"] is False and result["partial"] is False
    assert set(result["steady_state_error"]) == set(traj.vehicle.state_names)
    assert result["vehicle"] == ("tail" if traj.vehicle.tail else "no_tail") and result["controller"] == "pd"


def test_eval_cli_table_json_partial_and_bad_files(rollout, tmp_path, capsys):
    path, _ = rollout
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    bad = tmp_path / "bad.mcap"
    bad.write_text("not a run")
    assert main(["eval", str(path), str(cut), str(bad)]) == 1  # bad file: reported, the others evaluated
    captured = capsys.readouterr()
    assert "cut.mcap (partial)" in captured.out and path.name in captured.out
    assert "settling_time_x" in captured.out and "bad.mcap: not an MCAP file" in captured.err
    assert main(["eval", "--json", str(path), str(cut)]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["partial"] for r in lines] == [False, True]
    assert lines[1]["problems"][0].startswith("partial file")

    fixed = tmp_path / "fixed.mcap"
    assert main(["recover", str(cut), "-o", str(fixed)]) == 0
    assert "recovered" in capsys.readouterr().out
    assert not read_run(fixed).partial
    assert main(["recover", str(cut), "-o", str(fixed)]) == 1  # exists: nothing overwritten
    assert "exists" in capsys.readouterr().err


def test_eval_plots(rollout, tmp_path, capsys):
    path, _ = rollout
    assert main(["eval", "--json", "--plots", str(tmp_path / "plots"), str(path)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert len(result["plots"]) == 3 and all(Path(p).stat().st_size > 1000 for p in result["plots"])


def test_a_run_that_leaves_the_box_is_terminated(tmp_path):
    gains = tmp_path / "printed.yaml"
    replace(PDGains.default(False), printed_eq_3_18=True).to_yaml(gains)  # SPEC erratum 3.18: diverges
    out = tmp_path / "away.mcap"
    assert main(["rollout", "--controller", "pd", "--gains", str(gains), "--out", str(out), "--duration", "3"]) == 0
    result = evaluate(read_run(out))
    assert result["terminated"] is True and result["duration"] < 3.0


def test_own_gains_are_told_apart_and_a_partial_file_says_what_it_took(tmp_path, capsys):
    """A student's walkthrough (2026-12-22): every PD run read `pd` in eval's table, tuned or shipped, and
    a gains file without some keys (Table 6.1 has no theta_max) was completed from the shipped file unsaid."""
    partial = tmp_path / "partial.yaml"
    partial.write_text("k_px: 3.23\nk_dx: 2.57\nk_py: 4.45\nk_dy: 2.89\nk_ptheta: 11.79\nk_dtheta: 2.40\n")
    own, shipped = tmp_path / "own.mcap", tmp_path / "shipped.mcap"
    assert main(["rollout", "--controller", "pd", "--gains", str(partial), "--duration", "1", "--out", str(own)]) == 0
    err = capsys.readouterr().err
    assert f"{partial} does not give theta_max: taken from the shipped pd_gains_no_tail.yaml" in err
    assert main(["rollout", "--controller", "pd", "--duration", "1", "--out", str(shipped)]) == 0
    assert "does not give" not in capsys.readouterr().err
    assert [evaluate(read_run(p))["controller_detail"] for p in (own, shipped)] == ["pd (own gains)", "pd"]


def test_rollout_bad_input_is_a_one_line_error(tmp_path, capsys):
    out = tmp_path / "x.mcap"
    cases = [
        (["--controller", "policy"], "needs --policy"),
        (["--controller", "policy", "--policy", str(tmp_path / "none.npz")], ""),
        (["--controller", "pd", "--duration", "0"], "--duration"),
        (["--controller", "pd", "--start", "9", "0"], "outside the box of"),
        (["--controller", "pd", "--start", "nan", "0"], "finite"),
        (["--controller", "pd", "--gains", str(tmp_path / "missing.yaml")], "cannot read gains"),
    ]
    for argv, expected in cases:
        assert main(["rollout", *argv, "--out", str(out)]) == 1, argv
        err = capsys.readouterr().err
        assert err.startswith("birotor rollout: error:") and expected in err and "Traceback" not in err
    assert not out.exists()
