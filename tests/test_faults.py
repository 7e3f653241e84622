"""Fault injection on real processes: a controller, the recorder and the simulator killed mid-flight.

Each scenario is one graph on its own free ROS_DOMAIN_ID (discovery limited to this host), run once
by a module fixture and checked by one or more tests; the :class:`birotor.graph.Graph` context stops
every process it started (SIGINT, SIGTERM, SIGKILL) whatever happens. Realtime flights are a few
seconds of wall time. The figures these tests measure are the ones in docs/reliability.md.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from graph_helpers import close_probe

from birotor.graph import (
    SHM_DIR,
    Graph,
    clean_zombie_shm,
    free_domain_id,
    graph_env,
    recorded_statuses,
    sim_diagnostics,
)
from runlog.reader import read_run

pytestmark = [pytest.mark.ros, pytest.mark.timeout(120)]
STEP_NS = 10_000_000
# The sim starts when *it* sees its command publisher; the publisher may see the sim a moment
# later (more than birotor fly's 0.5 s on this loaded machine: step 0 then goes unanswered, a
# late step on cut motors). A longer settle keeps the start-up out of what these tests measure.
SETTLE = 1.5


def _wait_log(graph: Graph, name: str, text: str, timeout: float = 60.0, count: int = 1) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if graph.log(name, last=200_000).count(text) >= count:
            return
        if graph.procs[name].poll() is not None:
            break
        time.sleep(0.05)
    raise AssertionError(f"{name} never logged {text!r}:\n{graph.log(name)}")


def _new_graph(tmp: Path) -> Graph:
    return Graph(graph_env(free_domain_id()), tmp)


def _state_messages(path: Path) -> list[tuple[int, np.ndarray]]:
    """(stamp ns, [position..., velocity...]) of every recorded state, in file (arrival) order."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, _c, _m, msg in reader.iter_decoded_messages(topics=["/birotor/state"], log_time_order=False):
            out.append((msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec,
                        np.array([*msg.position, *msg.velocity])))
    return out


def _unanswered(run: Any) -> list[int]:
    """Steps whose state got no thrust command (by the lockstep tag the recorder logs commands at)."""
    answered = set(run.cmd_thrust.t_ns.tolist())
    return [int(t // STEP_NS) for t in run.state.t_ns[:-1] if int(t) not in answered]


def _switch_steps(path: Path, reason: str) -> list[int]:
    """The steps (log time / dt) of the mux's switch reports with ``reason`` in a run file."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [int(message.log_time // STEP_NS)
                for _s, _c, message, msg in reader.iter_decoded_messages(topics=["/diagnostics"])
                for status in msg.status if status.name.endswith("/mux")
                and any(kv.key == "reason" and kv.value == reason for kv in status.values)]


def _runs(steps: list[int]) -> list[list[int]]:
    """Consecutive steps grouped: [3, 4, 5, 9] -> [[3, 4, 5], [9]]."""
    out: list[list[int]] = []
    for k in steps:
        if out and k == out[-1][-1] + 1:
            out[-1].append(k)
        else:
            out.append([k])
    return out


def _cuts_since(diags: list[dict[str, str]], step: int, until: int | None = None) -> int:
    """Motor-cut steps counted on /diagnostics after ``step`` (from the last report at or before it)
    up to the end, or up to the last report at or before ``until``.

    Not from 0: on a loaded machine the first realtime steps may be cut too (the sim starts when
    it has discovered the command publisher, which may not have discovered the sim yet)."""

    def at(k: int) -> int:
        before = [int(d["motor_cut_steps"]) for d in diags if int(d["steps"]) <= k]
        return before[-1] if before else 0

    return (int(diags[-1]["motor_cut_steps"]) if until is None else at(until)) - at(step)


def _start_two_controllers(g: Graph, out: Path, names: list[str], timeout: float, sim: dict[str, Any]) -> None:
    """PD controllers ``names`` through the mux (each source ``timeout`` s), the recorder into ``out`` and
    the sim from (0.5, 0) with ``sim``'s parameters, waiting for every reader and exiting when done."""
    for name in names:
        g.start_node("controller", name, {"use_sim_time": True, "output": f"controllers/{name}/cmd"})
    g.start_node("mux", "mux", {"sources": names, **{f"{n}.timeout": timeout for n in names}})
    g.start_node("recorder", "recorder", {"out": str(out)})
    g.start_node("sim", "sim", {"start": [0.5, 0.0], "wait_for_subscribers": len(names) + 1, "wait_for_recorder": True,
                                "settle_time": SETTLE, "exit_when_done": True, **sim})


# --- 1. a controller SIGKILLed mid-flight, with a fallback source, then the fallback too ----------------
@pytest.fixture(scope="module")
def controller_kills(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Controllers a and b through the mux, realtime from (0.5, 0): a SIGKILLed ~1 s after the first
    answer went out (b takes over), then b 2 s later (no source left: the sim cuts the motors, the
    vehicle leaves the box)."""
    tmp = tmp_path_factory.mktemp("kills")
    out = tmp / "run.mcap"
    names = ["a", "b"]
    with _new_graph(tmp / "logs") as g:
        # realtime: the mux's source timeout is 5 steps (birotor fly's realtime value)
        _start_two_controllers(g, out, names, 0.05, {"mode": "realtime", "duration": 10.0, "command_timeout": 0.1})
        # The kills are timed from the mux's first forward ("-> a" in its log), not from "running
        # realtime": the realtime clock starts only at the first accepted command, and in CI
        # (2026-12-17) a killed 1 s after "running realtime" died before step 10, so the switch gap
        # fell out of what the test looks at (likely a first answer lost and retried 1 s later: not
        # seen). b's answers reach the mux from the first state on: a controller subscribes to the
        # state only once its commands' writer has matched the mux (controller_nodes.node). No probe
        # node joins this graph: with one subscribed to /clock and /diagnostics the sim's loop stood
        # still for ~320 ms in 3 of about 10 flights (39-42 missed ticks, a switch gap of 36 steps),
        # not seen without it; plausibly Fast DDS's shared-memory port health check
        # (eProsima/Fast-DDS#6535: ~333 ms).
        _wait_log(g, "sim", "running realtime")
        _wait_log(g, "mux", "-> a")
        time.sleep(1.0)
        g.procs["a"].send_signal(signal.SIGKILL)
        time.sleep(2.0)
        g.procs["b"].send_signal(signal.SIGKILL)
        rc = g.wait("sim", 60)
        assert rc == 0, g.log("sim")
        assert g.stop(["recorder"], timeout=10) == {"recorder": 0}, g.log("recorder")
        mux_log = g.log("mux", last=200_000)
    run = read_run(out)
    return {"out": out, "mux_log": mux_log, "run": run, "diags": sim_diagnostics(out),
            "last_cmd": int(run.cmd_thrust.t_ns[-1] // STEP_NS)}


def test_killed_controller_with_fallback_the_mux_switches_and_the_vehicle_settles(controller_kills: dict) -> None:
    run, diags, last_cmd = controller_kills["run"], controller_kills["diags"], controller_kills["last_cmd"]
    assert "active source: a -> b" in controller_kills["mux_log"]
    assert not run.partial, run.problems
    # Unanswered states: the first one or two (before the first answer) and the switch gap (the 0.05 s
    # source timeout + the mux's 0.01 s poll: ~6 steps; more on a loaded machine), the run that begins
    # after the mux's a -> b report, which carries the newest tag it had (a's last answer). A loaded
    # machine may leave more here and there (realtime: a stalled controller's answer comes after its
    # step), not part of the switch: beside two busy loops once a run of 18 after the switch's 6 (the
    # test took the longest run for the switch's then, 2026-12-22).
    runs = _runs([k for k in _unanswered(run) if 10 < k < last_cmd])
    assert runs, "no switch gap"
    (switch,) = _switch_steps(controller_kills["out"], "timeout fallback")
    gap = next((r for r in runs if abs(switch - (r[0] - 1)) <= 2), None)
    assert gap is not None and 1 <= len(gap) <= 25, (switch, runs)
    assert sum(len(r) for r in runs) - len(gap) <= 30, runs
    assert np.all(np.isfinite(run.state.values))
    settled = run.state.values[last_cmd]  # b flew it to the goal before it was killed in turn
    assert last_cmd > gap[-1] + 100
    assert np.max(np.abs(settled[:2])) < 0.05 and np.max(np.abs(settled[3:5])) < 0.1, settled
    # a gap shorter than the command timeout (0.1 s) is flown on the held command: no motor cut
    cuts = _cuts_since(diags, runs[0][0], until=last_cmd)
    assert cuts <= sum(max(0, len(r) - 10) for r in runs) + 2, (runs, cuts)
    print(f"FIGURES fallback: gap {len(gap)} steps {gap[0]}..{gap[-1]}, motor cuts {cuts}, "
          f"at step {last_cmd} {settled[:2].tolist()}")


def test_killed_controller_with_fallback_shows_on_diagnostics(controller_kills: dict) -> None:
    statuses = recorded_statuses(controller_kills["out"], "mux")
    assert statuses, "no birotor/mux status recorded"
    reasons = [d.get("reason") for d in statuses]
    assert "timeout fallback" in reasons, reasons  # a -> b when a was killed


def test_killed_controller_without_fallback_cuts_the_motors(controller_kills: dict) -> None:
    run, diags, last_cmd = controller_kills["run"], controller_kills["diags"], controller_kills["last_cmd"]
    assert "active source: b -> None" in controller_kills["mux_log"]
    last = diags[-1]
    # no command: the motors are cut 0.1 s (the command timeout) after the last one; it falls out of the box
    assert last["terminated"] == "true" and run.state.values[-1, 1] < -5.0
    steps = int(last["steps"])
    cut_after_kill = steps - last_cmd - 10
    assert cut_after_kill > 50
    assert abs(_cuts_since(diags, last_cmd) - cut_after_kill) <= 2, (last, last_cmd)
    print(f"FIGURES no fallback: last command step {last_cmd}, motor-cut steps after it "
          f"{_cuts_since(diags, last_cmd)} (expected {cut_after_kill}), left the box at step {steps}")
    assert int(last["rejected_commands"]) == 0
    # the recorded run shows the cut: /diagnostics' motor_cut_steps rises, the rotors spin down (4.27)
    cuts = [int(d["motor_cut_steps"]) for d in diags]
    assert cuts == sorted(cuts) and cuts[-1] > cuts[0]
    assert np.all(run.rotor_thrust.values[-1] < 0.01)
    assert np.all(np.isfinite(run.state.values))


def _kill_the_active_source(tmp: Path) -> tuple[float, list[str | None], dict[str, str], dict[str, str], str]:
    """One lockstep flight of _start_two_controllers' a and b whose active a is SIGKILLed mid-run: the
    mux's fallback delay after the kill [s], its switch reasons, the sim's and the mux's last status,
    the mux's log."""
    out = tmp / "run.mcap"
    with _new_graph(tmp / "logs") as g:
        # 120 s of sim time: several wall seconds at any speed seen, so that a is killed mid-run, and the
        # run ends with the sim's `finished` (after which the mux judges no silence)
        _start_two_controllers(g, out, ["a", "b"], 0.5,
                               {"mode": "lockstep", "duration": 120.0, "lockstep_timeout": 1.0})
        _wait_log(g, "sim", "running lockstep")
        _wait_log(g, "mux", "-> a")
        time.sleep(0.5)
        g.procs["a"].send_signal(signal.SIGKILL)
        killed_at = time.time()  # the ROS log's stamps are wall-clock seconds too
        _wait_log(g, "mux", "active source: a -> b")
        rc = g.wait("sim", 100)
        assert rc == 0, g.log("sim")
        assert g.stop(["recorder"], timeout=20) == {"recorder": 0}, g.log("recorder")
        mux_log = g.log("mux", last=200_000)
    stamp = re.search(r"\[(\d+\.\d+)\] \[[^]]*mux\]: timeout fallback: active source: a -> b", mux_log)
    assert stamp, mux_log[-3000:]
    statuses = recorded_statuses(out, "mux")
    reasons = [d.get("reason") for d in statuses if d.get("reason")]
    return float(stamp.group(1)) - killed_at, reasons, sim_diagnostics(out)[-1], statuses[-1], mux_log


def test_lockstep_killed_controller_falls_back_without_a_late_step(tmp_path: Path) -> None:
    """Lockstep, birotor fly's timeouts (sources 0.5 s, the sim's answer 1 s): a, the active source, is
    SIGKILLed mid-flight; b has answered the state a never will, then waits (no newer state comes). Was
    (2026-12-22, a third-party controller flown by hand): both silent past 0.5 s, `no source alive`,
    the sim's late step, then `selected`. Now: `timeout fallback` to b, and no late step.

    Unless the graph stalls: seen 1 in 6 flights beside two busy loops and once in a full suite
    (2026-12-22), the mux's fallback came about 1.0 s after the kill instead of 0.5 s (by the sim's step
    times), with the sim's late step and a `no source alive` and `selected` after the fallback. Most
    likely (not proven) the SIGKILLed Fast DDS participant holding up the others' writes to it over shared
    memory (synchronous publication: in the writer's own thread) until Fast DDS's port health check
    (`healthy_check_timeout_ms`, 1000 ms by default) finds its ports dead. So a flight that shows the
    stall is flown once more, and the strict figures are asked of the second; a mux that falls back too
    late every time, or never, still fails."""
    tries = []
    for attempt in range(2):
        delay, reasons, final, mux_status, mux_log = _kill_the_active_source(tmp_path / f"try{attempt}")
        print(f"FIGURES lockstep fallback: {delay:.2f} s after the kill, {final['steps']} steps, "
              f"{final['late_steps']} late, mux {reasons}")
        # In every flight: all steps flown, a -> b the first fallback, b active at the end.
        assert final["steps"] == "12000", final
        assert reasons[:2] == ["selected", "timeout fallback"] and mux_status.get("active") == "b", \
            (reasons, mux_status, mux_log[-3000:])
        tries.append((delay, reasons, final["late_steps"]))
        if reasons == ["selected", "timeout fallback"] and final["late_steps"] == "0":
            return
    pytest.fail(f"the graph stalled in both flights, or the mux fell back late: {tries}\n{mux_log[-3000:]}")


# --- 2. the recorder SIGKILLed: recovery keeps all but the last second ---------------------------------
class _ClockProbe:
    """The latest /clock and the tags of the thrust commands, heard by an rclpy node in the test process
    (its own context, the graph's domain)."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rosgraph_msgs.msg import Clock
        from std_msgs.msg import Float64MultiArray

        from birotor.ros_util import RELIABLE
        from sim_node.protocol import thrust_tag

        self.rclpy, self.context = rclpy, Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node("clock_probe", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.latest = -1
        self.node.create_subscription(Clock, "/clock", self._on_clock, RELIABLE)
        # In realtime a controller may miss a step (the sim holds the last command): the recorder is
        # judged against the answers that were sent, not against the steps.
        self.answers: list[int] = []
        self.node.create_subscription(Float64MultiArray, "/birotor/cmd/thrust",
                                      lambda m: self.answers.append(thrust_tag(m) or -1), RELIABLE)

    def _on_clock(self, msg: Any) -> None:
        self.latest = max(self.latest, msg.clock.sec * 1_000_000_000 + msg.clock.nanosec)

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)

    def close(self) -> None:
        close_probe(self.rclpy, self.executor, [self.node], [self.context])


def test_recorder_killed_recovery_loses_at_most_the_last_second(tmp_path: Path) -> None:
    part = tmp_path / "run.mcap.part"
    with _new_graph(tmp_path / "logs") as g:
        g.start_node("controller", "pd", {"use_sim_time": True})
        g.start_node("recorder", "recorder", {"out": str(part)})
        g.start_node("sim", "sim", {"mode": "realtime", "duration": 0.0, "start": [1.0, 0.5],
                                    "wait_for_subscribers": 2, "wait_for_recorder": True, "settle_time": SETTLE})
        probe = _ClockProbe(int(g.env["ROS_DOMAIN_ID"]))
        try:
            _wait_log(g, "sim", "running realtime")
            # Killed once 2.5 s of sim time were flown (its realtime clock starts at the first accepted
            # command, up to a second after the log line on a loaded machine): by the probe's /clock.
            deadline = time.monotonic() + 60
            while probe.latest < 2_500_000_000 and time.monotonic() < deadline:
                probe.spin_for(0.05)
            g.procs["recorder"].send_signal(signal.SIGKILL)
            probe.spin_for(0.02)  # what was in flight at the kill
            t_kill = probe.latest
            answers = list(probe.answers)
        finally:
            probe.close()
        assert g.procs["recorder"].wait(timeout=10) == -signal.SIGKILL
    assert t_kill > 2 * 10**9
    fixed = tmp_path / "fixed.mcap"
    proc = subprocess.run([sys.executable, "-m", "birotor.cli", "recover", str(part), "-o", str(fixed)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "the source is damaged" in proc.stdout or "intact chunk" in proc.stdout
    run = read_run(fixed)
    assert not run.partial and run.rosbag2 is not None, run.problems
    t = run.state.t_ns
    assert t[0] == 0 and np.all(np.diff(t) == STEP_NS)  # everything from the start, no hole
    lost_ns = t_kill - int(t[-1])
    print(f"FIGURES recorder kill: sim time at kill {t_kill / 1e9:.2f} s, recovered up to {t[-1] / 1e9:.2f} s, "
          f"lost {lost_ns / 1e9:.2f} s; {proc.stdout.strip()}")
    assert 0 <= lost_ns <= 1_000_000_000 + 5 * STEP_NS, (t_kill, int(t[-1]))
    for topic in ("/clock", "/birotor/rotor_thrust", "/birotor/odom"):
        assert run.message_counts[topic] >= len(t) - 2, (topic, run.message_counts)
    # The answers to the recovered states that the probe heard (from its first: it joined late), each
    # recorded. Log time of a recorded answer = its tag (runlog.recorder_node).
    heard = [tag for tag in answers if tag >= 0]
    assert heard, "the probe heard no thrust command"
    first = min(heard)
    sent = sum(1 for tag in heard if tag <= t[-1])
    recorded = int(np.count_nonzero((run.cmd_thrust.t_ns >= first) & (run.cmd_thrust.t_ns <= t[-1])))
    assert recorded >= sent - 2, (sent, recorded, first)


# --- 3. the simulator restarted under running controllers and recorder --------------------------------
@pytest.fixture(scope="module")
def sim_restart(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("restart")
    out = tmp / "run.mcap"
    sim = {"mode": "lockstep", "start": [1.0, 0.5], "wait_for_subscribers": 2, "wait_for_recorder": True,
           "settle_time": SETTLE, "exit_when_done": True}
    with _new_graph(tmp / "logs") as g:
        g.start_node("controller", "pd", {"use_sim_time": True, "output": "controllers/pd/cmd"})
        g.start_node("mux", "mux", {"sources": ["pd"], "pd.timeout": 0.5})
        g.start_node("recorder", "recorder", {"out": str(out)})
        g.start_node("sim", "sim", {**sim, "duration": 0.0})
        _wait_log(g, "sim", "running lockstep")
        time.sleep(1.0)
        g.procs["sim"].send_signal(signal.SIGKILL)
        assert g.procs["sim"].wait(timeout=10) == -signal.SIGKILL
        time.sleep(0.5)
        g.start_node("sim", "sim2", {**sim, "duration": 2.0})
        rc = g.wait("sim2", 90, watch=["pd", "mux", "recorder"])
        assert rc == 0, g.log("sim2")
        alive = {n: g.procs[n].poll() for n in ("pd", "mux", "recorder")}
        assert g.stop(["recorder"], timeout=10) == {"recorder": 0}, g.log("recorder")
    return {"out": out, "dir": tmp, "alive": alive, "states": _state_messages(out),
            "diags": recorded_statuses(out, "sim", file_order=True)}


def test_sim_restart_controllers_follow_the_new_clock(sim_restart: dict) -> None:
    from controller_nodes.pd import PDController
    from controller_nodes.runner import run as run_loop
    from sim_node.params import VehicleParams

    assert sim_restart["alive"] == {"pd": None, "mux": None, "recorder": None}  # nobody crashed on the jump
    states = sim_restart["states"]
    starts = [i for i, (t, _) in enumerate(states) if t == 0]
    assert len(starts) == 2, [t for t, _ in states[:3]]
    first, second = states[:starts[1]], states[starts[1]:]
    assert len(first) > 20  # the first sim flew a while before it was killed
    # after the jump back to t = 0 the second run is answered step by step, exactly as in one process
    assert [t for t, _ in second] == [k * STEP_NS for k in range(201)]
    traj = run_loop(PDController(VehicleParams.no_tail()), np.array([1.0, 0.5, 0, 0, 0, 0]), duration=2.0)
    np.testing.assert_allclose(np.array([s for _, s in second]), traj.states, atol=1e-9)
    before = run_loop(PDController(VehicleParams.no_tail()), np.array([1.0, 0.5, 0, 0, 0, 0]),
                      duration=(len(first) - 1) * 0.01)
    np.testing.assert_allclose(np.array([s for _, s in first]), before.states, atol=1e-9)
    final = sim_restart["diags"][-1]
    print(f"FIGURES restart: first run {len(first)} states, second {len(second)}, second final {final['steps']} "
          f"steps {final['late_steps']} late")
    assert (final["steps"], final["late_steps"], final["rejected_commands"]) == ("200", "0", "0"), final


def test_sim_restart_recorder_starts_a_new_file_or_marks_the_jump(sim_restart: dict) -> None:
    from mcap.reader import make_reader

    files = sorted(p.name for p in sim_restart["dir"].glob("*.mcap"))
    jumps = []
    with open(sim_restart["out"], "rb") as f:
        reader = make_reader(f)
        jumps = [r.metadata for r in reader.iter_metadata() if r.name.startswith("time_jump")]
        f.seek(0)
        chunks = list(make_reader(f).get_summary().chunk_indexes)
    assert len(files) == 1 and len(jumps) == 1, (files, jumps)  # one file, the jump marked (recorder_node doc)
    assert int(jumps[0]["to_ns"]) == 0 and int(jumps[0]["from_ns"]) > 0, jumps
    # the writer's chunk timing started again: no chunk spans more than ~1 s of sim time (+ one step)
    assert all(c.message_end_time - c.message_start_time <= 1_010_000_000 for c in chunks), \
        [(c.message_start_time, c.message_end_time) for c in chunks]


# --- 6. the soak: `birotor bench soak` (10 minutes, docs/reliability.md), not run by the suite ---------
def test_soak_memory_sampler_starts_with_the_first_step_and_summarizes() -> None:
    import os

    from birotor.soak import RssSampler

    class _Graph:  # the part of birotor.graph.Graph the sampler reads
        def __init__(self) -> None:
            self.procs = {"me": argparse.Namespace(pid=os.getpid())}
            self.text = "waiting for the graph"

        def log(self, name: str, last: int = 2000) -> str:
            return self.text

    graph, sampler = _Graph(), RssSampler(period=1e-6)
    sampler(graph)
    assert sampler.samples == {}  # start-up is not sampled
    graph.text += "\nrunning realtime, forever"
    for _ in range(30):
        time.sleep(1e-4)
        sampler(graph)
    summary = sampler.summary()["me"]
    assert summary["samples"] == 30 and summary["peak_mb"] > 1.0
    assert abs(summary["growth_mb"]) < 5.0


def test_soak_rejects_bad_options() -> None:
    from birotor.soak import SoakConfig

    for kwargs, word in (({"duration": 0.0}, "--duration"), ({"hogs": -1}, "--hogs"),
                         ({"max_missed": 2.0}, "--max-missed"), ({"sample_period": float("nan")}, "--sample")):
        with pytest.raises(ValueError, match=word):
            SoakConfig(**kwargs)


# --- 5. what killed nodes leave in /dev/shm --------------------------------------------------------
def _segment(directory: Path, name: str, age_s: float) -> tuple[Path, Path]:
    seg, lock = directory / f"fastrtps_{name}", directory / f"fastrtps_{name}_el"
    seg.write_bytes(b"segment")
    lock.write_bytes(b"")
    then = time.time() - age_s
    os.utime(lock, (then, then))
    return seg, lock


def test_clean_zombie_shm_removes_only_segments_nobody_holds(tmp_path: Path) -> None:
    import fcntl

    dead = _segment(tmp_path, "0123456789abcdef", 60.0)
    live = _segment(tmp_path, "fedcba9876543210", 60.0)
    young = _segment(tmp_path, "00000000aaaaaaaa", 0.0)  # may be a participant still starting
    others = [tmp_path / n for n in ("fastrtps_port7411", "fastrtps_port7411_el", "sem.fastrtps_port7411_mutex",
                                     "fastrtps_short_el", "notes_el")]
    for p in others:
        p.write_bytes(b"")
    with open(live[1], "rb") as held:  # another open file description: flock conflicts as across processes
        fcntl.flock(held, fcntl.LOCK_EX)
        assert clean_zombie_shm(tmp_path) == 1
    assert not dead[0].exists() and not dead[1].exists()
    assert all(p.exists() for p in (*live, *young, *others))
    assert clean_zombie_shm(tmp_path / "missing") == 0


def test_a_killed_nodes_shared_memory_segment_is_removed_and_a_live_ones_kept(tmp_path: Path) -> None:
    """Against real Fast DDS: the segment of a running node is held; once SIGKILLed, it is a zombie.
    (Port files, ``fastrtps_port<N>``, are left alone and not looked at.)"""
    def locks() -> set[str]:
        return {n for n in os.listdir(SHM_DIR) if re.fullmatch(r"fastrtps_[0-9a-z]{16}_el", n)}

    def locks_held_by(pid: int) -> set[str]:  # the lock files the process has open (it flocks them)
        held = set()
        for fd in os.listdir(f"/proc/{pid}/fd"):
            try:
                target = Path(os.readlink(f"/proc/{pid}/fd/{fd}"))
            except OSError:
                continue
            if target.parent == SHM_DIR and re.fullmatch(r"fastrtps_[0-9a-z]{16}_el", target.name):
                held.add(target.name)
        return held

    # Only pong's own segments are looked at and cleaned: other DDS processes on this machine (another
    # test run, a graph someone flies) may be creating theirs meanwhile (min_age_s 0 would take those).
    with _new_graph(tmp_path / "logs") as g:
        g.start_node("pong", "pong", {})
        pid = g.procs["pong"].pid
        deadline = time.monotonic() + 20.0
        while not locks_held_by(pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(0.5)  # (its participant's segments come together; one more look)
        mine = locks_held_by(pid)
        assert mine, "the node created no shared-memory segment"
        clean_zombie_shm(min_age_s=0.0, only=mine)
        assert mine <= locks(), "a live participant's segment was removed"
        g.procs["pong"].send_signal(signal.SIGKILL)
        assert g.procs["pong"].wait(timeout=10) == -signal.SIGKILL
        assert mine <= locks()  # nothing removes it by itself
        clean_zombie_shm(min_age_s=0.0, only=mine)
        assert not (mine & locks())
        assert not any((SHM_DIR / n[: -len("_el")]).exists() for n in mine)
