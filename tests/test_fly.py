"""``birotor fly``: the ROS 2 graph in real processes, against the in-process loop.

Each flight is ~2 s of sim time in lockstep on its own free ROS_DOMAIN_ID; the Graph context
of :func:`birotor.commands.fly.fly` stops every process, and a fixture checks none is left.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from graph_helpers import fly_args

from birotor.commands import fly as fly_cmd
from birotor.graph import recorded_statuses
from controller_nodes.pd import PDController, PDGains
from controller_nodes.runner import run as run_loop
from runlog.reader import read_run
from sim_node.params import VehicleParams

pytestmark = [pytest.mark.ros, pytest.mark.timeout(120)]
DURATION = 2.0


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) the process has used so far."""
    fields_ = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields_[11]) + int(fields_[12])) / os.sysconf("SC_CLK_TCK")


def _patient(plan: fly_cmd.FlyPlan) -> fly_cmd.FlyPlan:
    """fly's plan with a 10 s lockstep timeout: a flight compared exactly with the in-process run must not
    get a late step (a zero-order hold) from an answer that a loaded machine delayed past fly's 1 s."""
    return replace(plan, lockstep_timeout=10.0)


@dataclass(frozen=True)
class _PacedPlan(fly_cmd.FlyPlan):
    def sim_params(self) -> dict[str, Any]:
        return {**super().sim_params(), "recorder_max_lag": 0.2}


@pytest.fixture
def no_orphans():
    """Every node process a test starts is gone when it ends."""
    yield
    out = subprocess.run(["pgrep", "-f", "birotor.cli node"], capture_output=True, text=True).stdout.split()
    mine = [p for p in out if _parent_is_us(int(p))]
    assert not mine, f"node processes left behind: {mine}"


def _parent_is_us(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return int(stat.rsplit(")", 1)[1].split()[1]) == os.getpid()


@pytest.mark.parametrize("tail", [False, True], ids=["no_tail", "tail"])
def test_lockstep_flight_equals_in_process_run(tmp_path: Path, tail: bool, no_orphans: None,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    plan = _patient(fly_cmd.plan_from_args(fly_args(tail=tail, duration=DURATION, out=tmp_path / "fly.mcap")))
    if tail:  # an earlier run of the same name: replaced, and said (helper review 2026-12-22)
        (tmp_path / "fly.mcap").write_bytes(b"an earlier run")
    result = fly_cmd.fly(plan, tmp_path / "logs")
    replaced = f"birotor fly: replaced the previous {tmp_path / 'fly.mcap'}"
    assert (replaced in capsys.readouterr().err) == tail
    run = read_run(result.out)
    assert not run.problems and not run.partial
    vehicle = VehicleParams.for_tail(tail)
    gains = PDGains.from_dict(run.metadata["controller"]["gains"])  # the shipped gains, as flown
    traj = run_loop(PDController(vehicle, gains), np.array(plan.start), duration=DURATION)
    assert run.state.values.shape == traj.states.shape == (201, vehicle.state_dim)
    assert np.max(np.abs(run.state.values - traj.states)) <= 1e-9
    np.testing.assert_array_equal(run.state.t_ns, np.arange(201) * 10_000_000)
    # the recorder has every step of every topic, and the command of every step
    for topic in ("/clock", "/birotor/state", "/birotor/rotor_thrust", "/birotor/odom"):
        assert run.message_counts[topic] == 201, topic
    assert run.message_counts["/birotor/cmd/thrust"] >= 200
    np.testing.assert_allclose(run.cmd_thrust.values[:200], traj.commands[1:, :2], atol=1e-12)
    if tail:
        np.testing.assert_allclose(run.cmd_tail.values[:200], traj.commands[1:, 2], atol=1e-12)
    assert run.metadata["mode"] == "ros_graph" and run.metadata["sim_mode"] == "lockstep"
    assert result.exit_codes == {"sim": 0, "recorder": 0, "pd": 0, "mux": 0}
    # INTERFACES.md: every node runs with use_sim_time (each node's parameter file)
    for name in ("sim", "pd", "mux", "recorder"):
        params = yaml.safe_load((tmp_path / "logs" / f"{name}.yaml").read_text())["/**"]["ros__parameters"]
        assert params["use_sim_time"] is True, name
    # the QoS the publishers offered, as rosbag2 records it: the same as a rollout's file says
    from runlog.writer import GRAPH_WRITER_QOS

    qos = _channel_qos(result.out)
    for topic, info in qos.items():  # one profile per publisher: the publishers' own, not a fallback
        assert all(q == GRAPH_WRITER_QOS for q in info), (topic, info)
    assert {t: len(i) for t, i in qos.items()} == {t: 2 if t == "/diagnostics" else 1 for t in qos}  # sim + mux
    # recorded into fly.mcap.part, renamed once complete: the rosbag2 record names the final file
    bag = yaml.safe_load(_metadata_records(result.out)["rosbag2"]["serialized_metadata"])
    assert bag["relative_file_paths"] == ["fly.mcap"]


def _channel_qos(path: Path) -> dict[str, list]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return {c.topic: yaml.safe_load(c.metadata["offered_qos_profiles"]) for c in summary.channels.values()}


def _metadata_records(path: Path) -> dict[str, dict[str, str]]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


class _Switching:
    """In-process reference for a swap: controller a for states before ``at`` steps, then b."""

    def __init__(self, a: PDController, b: PDController, at: int) -> None:
        self.vehicle, self.a, self.b, self.at, self.k = a.vehicle, a, b, at, 0

    def reset(self) -> None:
        self.k = 0

    def compute(self, error: np.ndarray) -> np.ndarray:
        law = self.a if self.k < self.at else self.b
        self.k += 1
        return law.compute(error)

    def describe(self) -> dict:
        return {"type": "switching"}


def test_swap_mid_flight_loses_no_step(tmp_path: Path, no_orphans: None) -> None:
    vehicle = VehicleParams.no_tail()
    gains_b = replace(PDGains.default(False), k_px=1.5, k_dx=1.8)
    gains_b.to_yaml(tmp_path / "b.yaml")
    out = tmp_path / "swap.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "birotor.cli", "fly", "--duration", str(DURATION), "--out", str(out),
         "--swap-at", "1.0", "--swap-to", "pd", "--swap-gains", str(tmp_path / "b.yaml"), "--json"],
        capture_output=True, text=True, timeout=110,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    graph = result["graph"]
    assert graph["late_steps"] == 0 and graph["steps"] == 200 and graph["rejected_commands"] == 0
    assert result["steps"] == 200 and result["controller"] == "pd"
    assert result["controller_detail"] == "pd, then pd with other gains from 1 s"
    assert result["swap"] == {"at": 1.0, "to": "pd_2", "controller": "pd", "policy": None}
    run = read_run(out)
    assert run.metadata["swap"]["at"] == 1.0 and run.metadata["swap"]["controller"]["gains"]["k_px"] == 1.5
    gains_a = PDGains.from_dict(run.metadata["controller"]["gains"])
    ref = _Switching(PDController(vehicle, gains_a), PDController(vehicle, gains_b), at=100)
    traj = run_loop(ref, np.array([2.0, 0, 0, 0, 0, 0]), duration=DURATION)
    assert np.max(np.abs(run.state.values - traj.states)) <= 1e-9
    # and it did swap: without it the flight would differ
    plain = run_loop(PDController(vehicle, gains_a), np.array([2.0, 0, 0, 0, 0, 0]), duration=DURATION)
    assert np.max(np.abs(run.state.values - plain.states)) > 1e-3
    # The mux's switches in the run file: the first selection (held until the recorder reads /diagnostics,
    # wait_for_recorder), then the swap, and nothing at the end of the run (once the sim reports its run
    # finished, the sources' silence is no longer "no source alive").
    reasons = [(d["previous"], d["active"], d["reason"]) for d in recorded_statuses(out, "mux", file_order=True)
               if "reason" in d]
    assert reasons == [("", "pd", "selected"), ("pd", "pd_2", "selected")], reasons


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"duration": -1.0}, "--duration"),
        ({"swap_at": 1.0}, "--swap-at and --swap-to"),
        ({"swap_at": 9.0, "swap_to": "pd"}, "--swap-at must be within"),
        ({"controller": "policy"}, "--policy"),
        ({"gains": Path("/nonexistent.yaml")}, "no such file"),
        ({"start": (9.0, 0.0)}, "outside the box of"),
        ({"duration": 0.005}, "shorter than one step"),  # half a step rounds to none
        ({"lockstep_timeout": 0.0}, "--lockstep-timeout must be"),
        ({"lockstep_timeout": float("nan")}, "--lockstep-timeout must be"),
        ({"lockstep_timeout": 61.0}, "--lockstep-timeout must be"),
        ({"lockstep_timeout": 2.0, "mode": "realtime"}, "--lockstep-timeout applies to --mode lockstep"),
    ],
)
def test_bad_fly_options_are_one_line_errors(overrides: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        fly_cmd.plan_from_args(fly_args(**overrides))


def test_lockstep_timeout_reaches_the_sim() -> None:
    assert fly_cmd.plan_from_args(fly_args()).sim_params()["lockstep_timeout"] == 1.0
    plan = fly_cmd.plan_from_args(fly_args(lockstep_timeout=5.0))
    assert plan.lockstep_timeout == 5.0 and plan.sim_params()["lockstep_timeout"] == 5.0
    # the mux falls back at half the sim's wait: 0.5 s by default, later for a controller given longer
    assert fly_cmd.plan_from_args(fly_args()).mux_params()["pd.timeout"] == 0.5
    assert plan.mux_params()["pd.timeout"] == 2.5


def test_a_logs_path_that_is_a_file_is_a_one_line_error(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    proc = subprocess.run([sys.executable, "-m", "birotor.cli", "fly", "--logs", str(tmp_path / "notes.txt"),
                           "--out", str(tmp_path / "x.mcap")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and "--logs" in proc.stderr and "not a directory" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and (tmp_path / "notes.txt").read_text() == "mine"
    assert not (tmp_path / "x.mcap.part").exists()


def test_bad_gains_file_fails_before_any_process(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("pd_controller:\n  ros__parameters:\n    k_px: .nan\n")
    proc = subprocess.run([sys.executable, "-m", "birotor.cli", "fly", "--gains", str(bad), "--out",
                           str(tmp_path / "x.mcap")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert "k_px" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_policy_flight_with_hidden_state_leaving_the_box(tmp_path: Path, no_orphans: None) -> None:
    """A random policy with the ``state+rotor`` observation (its rotor-speed estimate is internal
    state, reset at t = 0) leaves the box: the graph ends the run at the same step as the runner."""
    from controller_nodes.policy import load_policy_controller
    from training.export import export_policy
    from training.observation import observation_dim

    vehicle = VehicleParams.with_tail()
    rng = np.random.default_rng(0)
    shapes = [(observation_dim(vehicle, "state+rotor"), 64), (64, 64), (64, vehicle.command_dim)]
    arrays = {}
    for k, s in enumerate(shapes):
        arrays[f"w{k}"] = (rng.standard_normal(s) / np.sqrt(s[0])).astype(np.float32)
        arrays[f"b{k}"] = (0.1 * rng.standard_normal(s[1])).astype(np.float32)
    policy = tmp_path / "random.npz"
    export_policy(arrays, policy, vehicle, "state+rotor", {"seed": 0, "command": ["test"]})
    plan = _patient(fly_cmd.plan_from_args(fly_args(tail=True, controller="policy", policy=str(policy),
                                                 duration=DURATION, out=tmp_path / "fly.mcap")))
    run = read_run(fly_cmd.fly(plan, tmp_path / "logs").out)
    traj = run_loop(load_policy_controller(policy, vehicle), np.array(plan.start), duration=DURATION)
    assert traj.terminated and len(traj.states) < 201  # the premise: it leaves the box early
    assert run.state.values.shape == traj.states.shape
    assert np.max(np.abs(run.state.values - traj.states)) <= 1e-9
    assert run.metadata["controller"]["type"] == "policy"


def test_a_recorder_killed_mid_flight_is_named_with_what_it_left(tmp_path: Path, no_orphans: None) -> None:
    """The recorder SIGKILLed once the recording has grown: the flight fails naming the signal and the
    ``.part`` it left, with the command that reads it (and that command reads it)."""
    import signal

    part = tmp_path / "run.mcap.part"
    seen: dict[str, int] = {}

    def kill(graph) -> None:
        if "start" not in seen and "running lockstep" in graph.log("sim"):
            seen["start"] = part.stat().st_size
        elif "start" in seen and "killed" not in seen and part.stat().st_size > seen["start"]:
            graph.procs["recorder"].send_signal(signal.SIGKILL)
            seen["killed"] = 1

    plan = fly_cmd.plan_from_args(fly_args(duration=60.0, out=tmp_path / "run.mcap"))
    with pytest.raises(ValueError) as failed:
        fly_cmd.fly(plan, tmp_path / "logs", monitor=kill)
    message = str(failed.value)
    assert "node recorder was killed by SIGKILL" in message, message
    assert f"the recording so far is in {part}" in message and f"`birotor recover {part}`" in message, message
    proc = subprocess.run([sys.executable, "-m", "birotor.cli", "recover", str(part)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_a_stalled_recorder_holds_the_lockstep_loop_and_loses_nothing(tmp_path: Path, no_orphans: None) -> None:
    """In lockstep the sim paces itself on the recorder's ``recorder/progress``: a recorder frozen for
    a second (SIGSTOP) stops the loop within ``recorder_max_lag`` (here 0.2 s) of sim time instead of letting
    the DDS queues overflow, and the file is whole."""
    import signal
    import time

    frozen: dict[str, float] = {}
    part = tmp_path / "run.mcap.part"

    def freeze(graph) -> None:
        # Frozen once the loop steps: the recording has grown past what the recorder wrote before
        # the first step (a chunk closes every second of sim time). Frozen at "running lockstep"
        # instead, the recorder could stop before the mux's writer matched it, and the mux then
        # holds the loop's first answer until it is thawed (wait_for_subscribers): no pacing to see.
        rec = graph.procs["recorder"]
        if "start_size" not in frozen and "running lockstep" in graph.log("sim"):
            frozen["start_size"] = part.stat().st_size
        elif "at" not in frozen and "start_size" in frozen and part.stat().st_size > frozen["start_size"]:
            rec.send_signal(signal.SIGSTOP)
            frozen["at"] = time.monotonic()
        elif "at" in frozen and "half" not in frozen and time.monotonic() - frozen["at"] > 0.5:
            frozen["half"] = _cpu_s(graph.procs["sim"].pid)
        elif "half" in frozen and "thawed" not in frozen and time.monotonic() - frozen["at"] > 1.0:
            frozen["cpu"] = _cpu_s(graph.procs["sim"].pid) - frozen["half"]  # the sim's, in the freeze's 2nd half
            rec.send_signal(signal.SIGCONT)
            frozen["thawed"] = time.monotonic()

    # A lag of 20 steps: the loop reaches it during the 1 s freeze even at 20 steps/s (a loaded machine);
    # at fly's 2 s it needed 200 steps/s.
    plan = _PacedPlan(**{f.name: getattr(fly_cmd.plan_from_args(fly_args(duration=6.0, out=tmp_path / "run.mcap")),
                                         f.name) for f in fields(fly_cmd.FlyPlan)})
    result = fly_cmd.fly(plan, tmp_path / "logs", monitor=freeze)
    assert "thawed" in frozen, "the flight ended before the recorder was thawed"
    sim_log = (tmp_path / "logs" / "sim.log").read_text()
    waits = [line for line in sim_log.splitlines() if "waits for the recorder" in line]
    assert waits and " 0 waits" not in waits[-1], sim_log[-2000:]
    # ... and it was the freeze that held it: flying flat out the sim uses most of a CPU, held it waits
    print(f"FIGURES stalled recorder: the sim's CPU in the freeze's second half {frozen['cpu']:.2f} s")
    assert frozen["cpu"] < 0.2, frozen
    run = read_run(result.out)
    assert not run.partial, run.problems
    # The sim said it was paused, and the mux took its silent source for neither dead nor recovered.
    assert any(d.get("state") == "paused" for d in recorded_statuses(result.out, "sim"))
    assert [d["reason"] for d in recorded_statuses(result.out, "mux") if "reason" in d] == ["selected"]
    steps = len(run.state.t_ns)
    assert steps == 601
    for topic, n in run.message_counts.items():
        if topic != "/diagnostics":
            assert n == steps, (topic, n, steps)


def test_progress_echo_prints_each_new_progress_line_of_the_sim_once() -> None:
    """``birotor fly``'s monitor: the sim's log lines ``progress: ...`` on stderr, each once."""
    import io

    class FakeGraph:
        text = "[INFO] [1.0] [birotor.sim]: running lockstep\n"

        def log(self, name: str) -> str:
            assert name == "sim"
            return self.text

    out, graph = io.StringIO(), FakeGraph()
    echo = fly_cmd.ProgressEcho(out, every=0.0)
    echo(graph)
    graph.text += "[INFO] [6.0] [birotor.sim]: progress: sim time 12.0 s of 100 s, 1800 steps/s\n"
    echo(graph)
    echo(graph)
    graph.text += "[INFO] [11.0] [birotor.sim]: progress: sim time 21.0 s of 100 s, 1800 steps/s\n"
    echo(graph)
    assert out.getvalue().splitlines() == ["birotor fly: sim time 12.0 s of 100 s, 1800 steps/s",
                                           "birotor fly: sim time 21.0 s of 100 s, 1800 steps/s"]
