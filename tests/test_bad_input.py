"""Bad input: garbage on the live command topics of a running graph, bad files and parameters.

Live topics: a tailed vehicle hovering in realtime under its PD controller, a recorder, and
this test as a hostile publisher (its own rclpy context on the graph's free ROS_DOMAIN_ID):
NaN, inf, negative, huge, wrong-length thrust; NaN and huge tail torque; a String on the thrust
topic; then a burst of 10,000 messages in one second. Files and parameters: every defect is a
one-line error before anything starts, and a node failing at start-up takes the whole graph
down with it (no process left: checked in /proc).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from graph_helpers import close_probe, fly_args, processes_mentioning

from birotor.commands import fly as fly_cmd
from birotor.graph import Graph, free_domain_id, graph_env, sim_diagnostics
from controller_nodes.policy import POLICY_DIR

pytestmark = [pytest.mark.ros, pytest.mark.timeout(120)]
SETTLE = 1.5  # see tests/test_faults.py: keeps the start-up race out of the counts
START = (0.0, 0.0)  # hovering at the goal


class _Hostile:
    """An rclpy node in the test process publishing on the graph's command topics."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64, Float64MultiArray, String

        from birotor.ros_util import RELIABLE

        self.rclpy, self.context = rclpy, Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node("hostile", namespace="/birotor", context=self.context)
        # Fast DDS refuses a second type for a topic within one participant: the wrong type gets its own
        self.other_context = Context()
        rclpy.init(context=self.other_context, domain_id=domain)
        self.other = rclpy.create_node("hostile_wrong_type", namespace="/birotor", context=self.other_context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.diags: list[dict[str, str]] = []
        self.states: list[np.ndarray] = []
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, RELIABLE)
        self.node.create_subscription(
            JointState, "state", lambda m: self.states.append(np.array([*m.position, *m.velocity])), RELIABLE)
        self.thrust = self.node.create_publisher(Float64MultiArray, "cmd/thrust", RELIABLE)
        self.tail = self.node.create_publisher(Float64, "cmd/tail_torque", RELIABLE)
        self.wrong = self.other.create_publisher(String, "cmd/thrust", RELIABLE)
        self.types = (Float64MultiArray, Float64, String)

    def _on_diag(self, msg: Any) -> None:
        self.diags.extend({kv.key: kv.value for kv in s.values} for s in msg.status if s.name == "birotor/sim")

    def spin_until(self, condition: Any, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            self.executor.spin_once(timeout_sec=0.02)
        return bool(condition())

    def spin_for(self, seconds: float) -> None:
        self.spin_until(lambda: False, seconds)

    def count(self, key: str) -> int:
        return int(self.diags[-1][key]) if self.diags else 0

    def close(self) -> None:
        close_probe(self.rclpy, self.executor, [self.other, self.node], [self.other_context, self.context])


REJECTED_THRUST = [[math.nan, 1.0], [math.inf, 0.0], [-math.inf, 1.0], [1.0, 2.0, 3.0], [], [2.0]]
CLAMPED_THRUST = [[-1.0, 2.0], [100.0, 2.0], [1e300, 1e300]]
REJECTED_TAIL = [math.nan, math.inf]
CLAMPED_TAIL = [50.0, -1e9]
BURST = 10_000
RT_PRIORITY = 10  # birotor fly's in realtime


@pytest.fixture(scope="module")
def hostile_flight(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("hostile")
    out = tmp / "run.mcap"
    figures: dict[str, Any] = {"out": out}
    with Graph(graph_env(free_domain_id()), tmp / "logs") as g:
        # Realtime priority for the loop's nodes, as birotor fly gives them in realtime (FlyPlan.realtime_priority;
        # without the privilege they warn and fly at normal priority): beside other load (4 busy loops on 2 cores)
        # a PD at normal priority was starved during the burst for ~1 s and the vehicle fell, not the bad input.
        g.start_node("controller", "pd", {"use_sim_time": True, "tail": True, "realtime_priority": RT_PRIORITY})
        g.start_node("recorder", "recorder", {"out": str(out), "tail": True})
        # The hostile participants join *before* the run: one joining mid-flight was seen to stall the
        # controller's answers for ~0.23 s (23 motor-cut steps, the vehicle dropped ~1 m) on a loaded
        # machine: discovery, not bad input. The sim waits for its state subscription (3 subscribers).
        h = _Hostile(int(g.env["ROS_DOMAIN_ID"]))
        # command_timeout 0.5 s (default 0.1): a controller stalled for over 0.1 s by the host (seen on
        # 2026-12-17: the vehicle dropped 0.98 m under motor cuts) is not bad input; the cut on signal
        # loss has its own tests (tests/test_faults.py). The bad commands come between the PD's answers.
        g.start_node("sim", "sim", {"mode": "realtime", "duration": 0.0, "tail": True, "start": list(START),
                                    "wait_for_subscribers": 3, "wait_for_recorder": True, "settle_time": SETTLE,
                                    "command_timeout": 0.5, "realtime_priority": RT_PRIORITY})
        try:
            Float64MultiArray, Float64, String = h.types
            assert h.spin_until(lambda: len(h.states) > 50 and h.thrust.get_subscription_count() >= 2
                                and h.tail.get_subscription_count() >= 2, 60), g.log("sim")
            base = {k: h.count(k) for k in ("rejected_commands", "clamped_commands")}
            figures["wrong_type_matches"] = h.wrong.get_subscription_count()
            for data in REJECTED_THRUST + CLAMPED_THRUST:  # paced: every one must be counted
                h.thrust.publish(Float64MultiArray(data=data))
                h.spin_for(0.03)
            for value in REJECTED_TAIL + CLAMPED_TAIL:
                h.tail.publish(Float64(data=value))
                h.spin_for(0.03)
            for _ in range(3):
                h.wrong.publish(String(data="[1.0, 2.0]"))
            want_rej = base["rejected_commands"] + len(REJECTED_THRUST) + len(REJECTED_TAIL)
            want_clamp = base["clamped_commands"] + len(CLAMPED_THRUST) + len(CLAMPED_TAIL)
            h.spin_until(lambda: h.count("rejected_commands") >= want_rej and h.count("clamped_commands")
                         >= want_clamp, 10)
            h.spin_for(0.3)
            figures["paced"] = {k: h.count(k) - base[k] for k in base}
            # the burst: 10,000 non-finite commands within one second
            figures["burst_at_state"] = len(h.states)
            before = h.count("rejected_commands")
            steps_before = int(h.diags[-1]["steps"])
            t0 = time.monotonic()
            for batch in range(10):
                for _ in range(BURST // 10):
                    h.thrust.publish(Float64MultiArray(data=[math.nan, math.nan]))
                h.spin_until(lambda b=batch: time.monotonic() - t0 >= 0.1 * (b + 1), 1.0)
            figures["burst_seconds"] = time.monotonic() - t0
            n_states = len(h.states)
            h.spin_until(lambda: len(h.states) > n_states + 100, 20)  # a second of flight after it
            figures["burst_counted"] = h.count("rejected_commands") - before
            figures["burst_steps"] = int(h.diags[-1]["steps"]) - steps_before
            figures["states"] = list(h.states)
        finally:
            h.close()
        alive = {n: p.poll() for n, p in g.procs.items()}
        figures["alive"] = alive
        codes = g.stop(["sim"], timeout=10)
        codes.update(g.stop(["recorder"], timeout=10))
        codes.update(g.stop())
        figures["codes"] = codes
    figures["diags"] = sim_diagnostics(out)
    return figures


def test_bad_commands_are_rejected_or_clamped_and_counted_exactly(hostile_flight: dict) -> None:
    f = hostile_flight
    assert f["alive"] == {"pd": None, "recorder": None, "sim": None}  # nothing crashed
    assert f["codes"] == {"sim": 0, "recorder": 0, "pd": 0}
    assert f["paced"] == {"rejected_commands": len(REJECTED_THRUST) + len(REJECTED_TAIL),
                          "clamped_commands": len(CLAMPED_THRUST) + len(CLAMPED_TAIL)}
    assert f["wrong_type_matches"] == 0  # a String on cmd/thrust never reaches the sim (DDS type match)
    states = np.array(f["states"])
    assert np.all(np.isfinite(states))
    # a clamped command is flown for one step (f_max, tau_max) before the next answer: still hovering
    assert np.max(np.abs(states[:, :2] - np.array(START))) < 0.5, (
        int(np.argmax(np.abs(states[:, 1] - START[1]))), len(states), f["diags"][-1], f.get("burst_at_state"))


def test_a_burst_of_10000_messages_in_a_second_changes_nothing(hostile_flight: dict) -> None:
    f = hostile_flight
    # the target is 10,000 in one second; a loaded machine may take this Python publisher longer
    assert f["burst_seconds"] < 10.0
    # every message the sim received was rejected and counted; with keep-last depth 10 a burst
    # overruns the reader's queue, so it is at most all of them
    print(f"FIGURES burst: {BURST} sent in {f['burst_seconds']:.2f} s, {f['burst_counted']} counted rejected, "
          f"{f['burst_steps']} steps meanwhile; paced {f['paced']}")
    assert 1 <= f["burst_counted"] <= BURST
    assert f["burst_steps"] >= 100  # the loop went on stepping through it
    assert f["alive"]["sim"] is None and np.all(np.isfinite(np.array(f["states"])))


def test_the_recorder_keeps_the_evidence(hostile_flight: dict) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    thrust: list[list[float]] = []
    tail: list[float] = []
    with open(hostile_flight["out"], "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _s, channel, _m, msg in reader.iter_decoded_messages(
                topics=["/birotor/cmd/thrust", "/birotor/cmd/tail_torque"]):
            if channel.topic.endswith("thrust"):
                thrust.append(list(msg.data))
            else:
                tail.append(msg.data)

    def seen(data: list[float]) -> bool:
        return any(len(d) == len(data) and all(a == b or (a != a and b != b) for a, b in zip(d, data, strict=True))
                   for d in thrust)

    for data in REJECTED_THRUST + CLAMPED_THRUST:
        assert seen(data), data
    for value in CLAMPED_TAIL:
        assert value in tail
    assert sum(1 for v in tail if not math.isfinite(v)) >= len(REJECTED_TAIL)
    burst_recorded = sum(1 for d in thrust if len(d) == 2 and all(math.isnan(v) for v in d))
    print(f"FIGURES evidence: {len(thrust)} thrust commands recorded, {burst_recorded} of the burst, "
          f"final diagnostics {hostile_flight['diags'][-1]}")
    assert burst_recorded >= 1
    final = hostile_flight["diags"][-1]
    counted = len(REJECTED_THRUST) + len(REJECTED_TAIL) + hostile_flight["burst_counted"]
    assert int(final["rejected_commands"]) >= counted
    assert int(final["clamped_commands"]) >= len(CLAMPED_THRUST) + len(CLAMPED_TAIL)


# --- bad files ---------------------------------------------------------------------------------------
class _Evil:
    """Unpickling this would create a file: the loader must never unpickle."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (Path.touch, (self.marker,))


def _policy(tmp: Path, name: str, weights: bytes | None, update_hash: bool = True) -> Path:
    """A copy of the shipped tailed policy, its weights replaced by ``weights`` (hash updated or not)."""
    desc = json.loads((POLICY_DIR / "p2p_tail.json").read_text())
    npz = tmp / f"{name}.npz"
    if weights is None:
        shutil.copy(POLICY_DIR / "p2p_tail.npz", npz)
    else:
        npz.write_bytes(weights)
    if update_hash:
        desc["sha256"] = hashlib.sha256(npz.read_bytes()).hexdigest()
    desc["weights"] = npz.name
    (tmp / f"{name}.json").write_text(json.dumps(desc))
    return npz


def _npz_bytes(arrays: dict[str, np.ndarray], tmp: Path, allow_object: bool = False) -> bytes:
    path = tmp / "scratch.npz"
    np.savez(path, **arrays)
    return path.read_bytes()


def _bad_policies(tmp: Path) -> list[tuple[str, Path, str]]:
    good = (POLICY_DIR / "p2p_tail.npz").read_bytes()
    with np.load(POLICY_DIR / "p2p_tail.npz") as z:
        arrays = {k: z[k] for k in z.files}
    corrupt = bytearray(good)
    with zipfile.ZipFile(POLICY_DIR / "p2p_tail.npz") as z:
        info = z.infolist()[0]
    mid = info.header_offset + 30 + len(info.filename) + info.compress_size // 2  # inside the first array's data
    corrupt[mid:mid + 16] = bytes(16)
    wrong = dict(arrays, w0=np.zeros((arrays["w0"].shape[0] + 3, arrays["w0"].shape[1]), dtype=np.float32))
    objects = dict(arrays, w0=np.array([{"x": 1}], dtype=object))
    marker = tmp / "unpickled"
    tampered = bytearray(good)
    tampered[len(good) // 2] ^= 0xFF
    return [
        ("pickled", _policy(tmp, "pickled", pickle.dumps({"w0": _Evil(marker)})), "pickle"),
        ("object_array", _policy(tmp, "objects", _npz_bytes(objects, tmp)), "without pickle"),
        ("truncated", _policy(tmp, "truncated", good[: len(good) // 2]), "cannot be read"),
        ("corrupt", _policy(tmp, "corrupt", bytes(corrupt)), "cannot be read"),
        ("wrong_shape", _policy(tmp, "wrong", _npz_bytes(wrong, tmp)), "layer 0"),
        ("hash_mismatch", _policy(tmp, "tampered", bytes(tampered), update_hash=False), "sha256"),
        ("no_tail_vehicle", _policy(tmp, "fine", None), "trained with tail"),
    ]


def _children() -> list[int]:
    """Live child processes of this test process (from /proc)."""
    me, found = os.getpid(), []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            if int(fields[1]) == me and fields[0] != "Z":
                found.append(int(entry.name))
    return found


def test_fly_never_truncates_a_recording_in_progress_or_cut_short(tmp_path: Path, monkeypatch: Any) -> None:
    """The .part a running or cut-short flight holds is refused, bytes intact, before any process
    starts; a flight that fails before its recorder wrote anything leaves no empty .part."""
    out = tmp_path / "run.mcap"
    part = tmp_path / "run.mcap.part"
    part.write_bytes(b"\x89MCAP0\r\n what a killed recorder left")
    before = set(_children())
    with pytest.raises(ValueError, match=r"run\.mcap\.part exists: another flight is recording into it, or one was "
                                         r"cut short \(`birotor recover .*run\.mcap\.part` reads what it holds\)"):
        fly_cmd.fly(fly_cmd.plan_from_args(fly_args(out=out)), tmp_path / "work")
    assert part.read_bytes() == b"\x89MCAP0\r\n what a killed recorder left" and not out.exists()
    assert not (tmp_path / "work").exists() and set(_children()) <= before
    part.unlink()

    def no_domain(*_args: Any, **_kwargs: Any) -> int:
        raise OSError("no free ROS_DOMAIN_ID in 1..101 on this host")

    monkeypatch.setattr("birotor.graph.free_domain_id", no_domain)
    with pytest.raises(OSError, match="no free ROS_DOMAIN_ID"):
        fly_cmd.fly(fly_cmd.plan_from_args(fly_args(out=out)), tmp_path / "work")
    assert not part.exists() and not out.exists()


def test_bad_policy_files_fail_before_any_process(tmp_path: Path) -> None:
    before = set(_children())
    for case, path, message in _bad_policies(tmp_path):
        tail = case != "no_tail_vehicle"
        plan = fly_cmd.plan_from_args(fly_args(tail=tail, controller="policy", policy=str(path),
                                                out=tmp_path / f"{case}.mcap"))
        work = tmp_path / f"work_{case}"
        with pytest.raises(ValueError, match=message) as err:
            fly_cmd.fly(plan, work)
        assert "\n" not in str(err.value), (case, str(err.value))
        assert not work.exists() or not list(work.glob("*.log")), case  # no node was started
        assert not (tmp_path / f"{case}.mcap").exists() and not (tmp_path / f"{case}.mcap.part").exists()
    assert not (tmp_path / "unpickled").exists()  # the pickle was never executed
    assert set(_children()) <= before


@pytest.mark.parametrize(("text", "message"), [
    ("k_px: [1.0, 2.0\n", "not valid YAML: line 2, column 1: expected ',' or ']'"),
    ("k_pz: 1.0\n", "unknown PD gain"),
    ("- 1\n- 2\n", "expected a mapping"),
    ("k_px: fast\n", "k_px"),
])
def test_bad_gains_files_fail_before_any_process(tmp_path: Path, text: str, message: str) -> None:
    gains = tmp_path / "gains.yaml"
    gains.write_text(text)
    plan = fly_cmd.plan_from_args(fly_args(gains=gains, out=tmp_path / "x.mcap"))
    with pytest.raises(ValueError, match=message) as err:
        fly_cmd.fly(plan, tmp_path / "work")
    assert "\n" not in str(err.value)
    assert not list((tmp_path / "work").glob("*.log")) if (tmp_path / "work").exists() else True
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize(("overrides", "message"), [
    ({"domain_id": 500}, "--domain-id"),
    ({"duration": math.inf}, "--duration"),
    ({"start": (math.nan, 0.0)}, "--start"),
    ({"swap_at": 1.0, "swap_to": "policy"}, "--swap-policy"),
    ({"swap_at": 1.0, "swap_to": "policy", "swap_policy": "p2p_no_tail", "swap_gains": Path("g.yaml")},
     "--swap-gains applies to --swap-to pd"),
    ({"controller": "policy", "policy": "p2p_no_tail", "gains": Path("g.yaml")}, "--gains applies to --controller pd"),
    ({"seed": -5}, "--seed must be a non-negative integer"),
    ({"duration": 0.001}, "shorter than one step"),
    ({"duration": 1e308}, "more than a run's sim time can count"),
    ({"start": (5.5, 0.0)}, r"outside the box of \+-5 m in x and in y"),
])
def test_out_of_range_fly_options_are_errors(overrides: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        fly_cmd.plan_from_args(fly_args(**overrides))


def test_fly_takes_its_start_as_rollout_does() -> None:
    """The same options fly the same run: (2, 0) by default, --start as given, and a --seed without --start draws
    the start state as birotor rollout does (before, fly recorded the seed and flew from (2, 0))."""
    import argparse

    from birotor.commands import rollout as rollout_cmd
    from sim_node.params import VehicleParams

    def rollout_start(**overrides: object) -> tuple[float, ...]:
        parser = argparse.ArgumentParser()
        rollout_cmd.configure(parser)
        args = parser.parse_args(["--controller", "pd"])
        vars(args).update(overrides)
        return tuple(float(v) for v in rollout_cmd.start_state(args, VehicleParams.no_tail()))

    for overrides in ({}, {"start": (1.0, -0.5)}, {"seed": 5}, {"seed": 5, "start": (1.0, -0.5)}):
        assert fly_cmd.plan_from_args(fly_args(**overrides)).start == rollout_start(**overrides), overrides
    assert fly_cmd.plan_from_args(fly_args()).start[:2] == (2.0, 0.0)
    assert fly_cmd.plan_from_args(fly_args(seed=5)).start[:2] != (2.0, 0.0)
    # The drawn positions are errors (SPEC 2: a goal is a shift of coordinates): around --goal, the rest the same.
    shifted = fly_cmd.plan_from_args(fly_args(seed=5, goal=(4.0, -1.0))).start
    assert shifted == rollout_start(seed=5, goal=(4.0, -1.0))
    np.testing.assert_allclose(np.subtract(shifted, rollout_start(seed=5)), [4.0, -1.0, 0, 0, 0, 0], atol=1e-12)


def _cli(*argv: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "birotor.cli", *argv], capture_output=True, text=True,
                          timeout=timeout, env=graph_env(free_domain_id()))


def test_bad_node_parameters_and_policy_are_one_line_errors(tmp_path: Path) -> None:
    bad = _bad_policies(tmp_path)[0][1]  # the pickled one
    cases = [
        (["node", "controller", "--ros-args", "-p", "controller:=policy", "-p", f"policy_file:={bad}",
          "-p", "tail:=true"], "pickle"),
        (["node", "sim", "--ros-args", "-p", "command_timeout:=-1.0"], "command_timeout"),
        (["node", "sim", "--ros-args", "-p", "start:=[1.0, 2.0, 3.0]"], "start must be"),
    ]
    for argv, message in cases:
        proc = _cli(*argv)
        assert proc.returncode == 2, (argv, proc.stderr[-2000:])
        assert message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert not (tmp_path / "unpickled").exists()
    proc = _cli("fly", "--durration", "1")
    assert proc.returncode == 2 and "unrecognized arguments: --durration" in proc.stderr


def test_duplicate_mux_sources_are_a_one_line_error() -> None:
    proc = _cli("node", "mux", "--ros-args", "-p", "sources:=['a', 'a']")
    assert proc.returncode == 2 and "unique" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-2000:]


def test_unknown_node_parameter_is_an_error() -> None:
    proc = _cli("node", "sim", "--ros-args", "-p", "comand_timeout:=0.5", "-p", "duration:=0.01",
                "-p", "wait_for_subscribers:=0", "-p", "exit_when_done:=true")
    assert proc.returncode == 2 and "unknown parameter comand_timeout" in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and "command_timeout" in proc.stderr  # the declared names are listed
    proc = _cli("node", "mux", "--ros-args", "-p", "sources:=['a']", "-p", "a.timeuot:=0.2")
    assert proc.returncode == 2 and "unknown parameter a.timeuot" in proc.stderr, proc.stderr[-2000:]


def test_node_failing_at_start_takes_the_graph_down(tmp_path: Path) -> None:
    """The recorder dies (SIGKILL) as soon as it starts, after the controller and the mux, while
    the sim waits for the graph: the flight is a one-line error naming it, and no process of the
    graph survives. (A recording that cannot be created at all, e.g. in /proc, is refused before
    any process starts.)"""
    refused = subprocess.run([sys.executable, "-m", "birotor.cli", "fly", "--duration", "1", "--out",
                              "/proc/birotor_h8_run.mcap", "--logs", str(tmp_path / "none")],
                             capture_output=True, text=True, timeout=60)
    assert refused.returncode == 1 and refused.stderr.count("\n") == 1, refused.stderr
    assert "cannot create the recording /proc/birotor_h8_run.mcap.part: No such file or directory" in refused.stderr
    assert not (tmp_path / "none").exists()
    logs = tmp_path / "logs"
    proc = subprocess.Popen([sys.executable, "-m", "birotor.cli", "fly", "--duration", "1", "--out",
                             str(tmp_path / "run.mcap"), "--logs", str(logs)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        killed = None
        deadline = time.monotonic() + 60
        while killed is None and time.monotonic() < deadline and proc.poll() is None:
            for pid in processes_mentioning(logs):
                try:
                    if b"node\0recorder" in Path(f"/proc/{pid}/cmdline").read_bytes():
                        os.kill(pid, signal.SIGKILL)
                        killed = pid
                except OSError:
                    pass
            time.sleep(0.005)
        assert killed is not None, "the recorder never started"
        _, err = proc.communicate(timeout=100)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=20)
    assert proc.returncode == 1, err
    assert err.startswith("birotor") or "error" in err.splitlines()[0], err
    assert "recorder" in err and "Traceback" not in err.split("\n", 1)[0], err
    assert "node recorder was killed by SIGKILL" in err, err
    assert not (tmp_path / "run.mcap.part").exists() or "birotor recover" in err, err  # (empty: removed)
    assert (logs / "pd.log").exists()  # the graph had started
    time.sleep(0.2)
    assert not processes_mentioning(logs), "processes of the failed graph are still running"
