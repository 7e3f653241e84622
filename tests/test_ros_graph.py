"""The graph's nodes in real processes: bad commands on the live topic, bad parameters, the
recorder's clean finish on SIGTERM, the mux's fall-back when a controller dies.

Each test runs on its own free ROS_DOMAIN_ID, discovery limited to this host; the Graph
context stops every process (SIGINT, SIGTERM, SIGKILL) whatever happens.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from graph_helpers import close_probe, processes_mentioning

from birotor.graph import Graph, free_domain_id, graph_env, recorded_statuses, sim_diagnostics
from runlog.reader import read_run
from sim_node.protocol import ANSWER_KEY, tag_thrust, thrust_tag

pytestmark = [pytest.mark.ros, pytest.mark.timeout(120)]


def test_answer_tag_round_trip() -> None:
    from std_msgs.msg import Float64MultiArray

    msg = tag_thrust(Float64MultiArray(data=[1.0, 2.0]), 1_230_000_000)
    assert msg.layout.dim[0].label == f"{ANSWER_KEY}1230000000" and msg.layout.dim[0].size == 2
    assert thrust_tag(msg) == 1_230_000_000
    assert thrust_tag(Float64MultiArray(data=[1.0, 2.0])) is None


@pytest.fixture
def graph(tmp_path: Path):
    domain = free_domain_id()
    with Graph(graph_env(domain), tmp_path / "logs") as g:
        g.domain_id = domain  # type: ignore[attr-defined]
        yield g


class _Probe:
    """An rclpy node in the test process on the graph's domain."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from rclpy.context import Context

        self.rclpy = rclpy
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node("probe", namespace="/birotor", context=self.context)
        from rclpy.executors import SingleThreadedExecutor

        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_until(self, condition, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            self.executor.spin_once(timeout_sec=0.05)
        return condition()

    def close(self) -> None:
        close_probe(self.rclpy, self.executor, [self.node], [self.context])


def test_an_untagged_controller_keeps_its_lockstep_pairing_through_a_command_before_the_run(graph: Graph) -> None:
    """A third-party controller that does not tag its answers (README, "Pairing in lockstep") sends a
    command before the run, while the sim still settles (settle_time 1 s): it answers no state, so it is
    counted stale (SimCore) and never flown; the states flown are exactly those of the same answers
    stepped in this process. What this does not stage: a command queued in the few microseconds
    between an answer's step and the next state's publication, which the node drops
    (SimNode._drop_queued_commands) -- no test from outside the process can place one there
    deterministically (helper review 2026-12-22: with settle_time 0 an early command was flown at
    state 0 in 3 of 6 runs, the real answer then dropped and the loop in step from state 1 on)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from birotor.ros_util import RELIABLE
    from sim_node import ros_messages as rm
    from sim_node.params import VehicleParams
    from sim_node.world import World

    vehicle = VehicleParams.no_tail()
    hover = vehicle.hover_thrust

    def answer_for(k: int) -> list[float]:  # each state's own answer, told apart by its value
        return [hover + 0.01 * (k % 10), hover]

    probe = _Probe(graph.domain_id)  # type: ignore[attr-defined]
    states: dict[int, np.ndarray] = {}
    diags: list[tuple[int, dict[str, str]]] = []
    try:
        pub = probe.node.create_publisher(Float64MultiArray, "cmd/thrust", RELIABLE)

        def on_state(msg: JointState) -> None:
            k = round(rm.time_to_ns(msg.header.stamp) / 1e7)
            first = k not in states
            states[k] = rm.state_from_msg(vehicle, msg)
            if first:
                pub.publish(Float64MultiArray(data=answer_for(k)))

        probe.node.create_subscription(JointState, "state", on_state, RELIABLE)
        probe.node.create_subscription(
            DiagnosticArray, "/diagnostics",
            lambda m: diags.extend((s.level, {kv.key: kv.value for kv in s.values}) for s in m.status
                                   if s.name == "birotor/sim"), RELIABLE)
        graph.start_node("sim", "sim", {"mode": "lockstep", "duration": 0.3, "start": [0.5, 0.0],
                                        "settle_time": 3.0, "lockstep_timeout": 5.0})  # margins for load
        assert probe.spin_until(lambda: pub.get_subscription_count() >= 1, 30), graph.log("sim")
        pub.publish(Float64MultiArray(data=[0.0, 0.0]))  # motors off; the sim still settles for 3 s: before state 0
        assert probe.spin_until(lambda: any(d.get("state") == "finished" for _, d in diags), 60), graph.log("sim")
    finally:
        probe.close()
    level, final = next((lv, d) for lv, d in diags if d.get("state") == "finished")
    assert final["steps"] == "30" and final["late_steps"] == "0", final
    assert level in (0, b"\x00"), level  # OK: a stale reply is not a fault (DiagnosticStatus.level is a byte)
    assert final["stale_replies"] == "1", final
    assert graph.log("sim").count("untagged thrust commands") == 1  # said once, at the first untagged answer
    world = World(vehicle)
    world.reset(np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0]))
    expected = {0: world.state.copy()}
    for k in range(30):
        expected[k + 1] = world.step(np.array(answer_for(k))).copy()
    assert sorted(states) == list(range(31))
    diff = max(float(np.max(np.abs(states[k] - expected[k]))) for k in range(31))
    assert diff <= 1e-9, diff


def test_bad_commands_on_the_live_topic_are_rejected_and_counted(graph: Graph, tmp_path: Path) -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from birotor.ros_util import RELIABLE

    graph.start_node("controller", "pd", {"use_sim_time": True})
    # the probe joins before the run starts (a participant joining mid-flight can stall the answers on a
    # loaded machine, tests/test_bad_input.py): the sim waits for its state subscription too
    probe = _Probe(graph.domain_id)  # type: ignore[attr-defined]
    try:
        diags: list[dict[str, str]] = []
        states: list[np.ndarray] = []
        probe.node.create_subscription(
            DiagnosticArray, "/diagnostics",
            lambda m: diags.extend({kv.key: kv.value for kv in s.values} for s in m.status), RELIABLE)
        probe.node.create_subscription(
            JointState, "state", lambda m: states.append(np.array([*m.position, *m.velocity])), RELIABLE)
        pub = probe.node.create_publisher(Float64MultiArray, "cmd/thrust", RELIABLE)
        graph.start_node("sim", "sim", {"mode": "realtime", "duration": 0.0, "wait_for_subscribers": 2,
                                        "settle_time": 0.5})
        assert probe.spin_until(lambda: len(states) > 20 and pub.get_subscription_count() >= 1, 60), graph.log("sim")
        bad = [[math.nan, 1.0], [1.0, 2.0, 3.0], [math.inf, 0.0], []]
        for data in bad:
            pub.publish(Float64MultiArray(data=data))
        assert probe.spin_until(lambda: diags and int(diags[-1]["rejected_commands"]) >= len(bad), 20), diags[-1:]
        n = len(states)
        assert probe.spin_until(lambda: len(states) > n + 20, 20)
        assert all(np.all(np.isfinite(s)) for s in states)
        last = diags[-1]
        assert "rejected thrust command" in last["last_problem"]
        assert abs(states[-1][1]) < 1.0  # the controller kept flying it: still hovering near the start
    finally:
        probe.close()
    codes = graph.stop()
    assert codes == {"pd": 0, "sim": 0}


def test_bad_node_parameter_is_a_one_line_error() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "birotor.cli", "node", "sim", "--ros-args", "-p", "mode:=warp", "-p", "dt:=0.01"],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2
    assert "mode must be one of" in proc.stderr and "Traceback" not in proc.stderr


TIMEOUT = 0.25  # the mux's source timeout in the fallback test, wall s


def test_recorder_finishes_the_file_on_sigterm_and_mux_falls_back(graph: Graph, tmp_path: Path) -> None:
    """Two controllers through the mux, free-running (realtime); select live on mux/select; kill
    the active one: the backup takes over; SIGTERM the recorder: a complete, readable file."""
    out = tmp_path / "run.mcap"
    for name in ("a", "b"):
        graph.start_node("controller", name, {"use_sim_time": True, "output": f"controllers/{name}/cmd"})
    # 0.25 s: a source silent for 5 steps is not dead on a loaded machine (load average ~9 made
    # spurious a -> b fallbacks with 0.05 s); the fallback below then costs ~25 steps. b, the backup,
    # gets 4 times that: once (a fresh clone beside another job) b was silent for over 0.25 s just as a
    # died, and the mux fell back through None (a -> None, None -> b): load, not the fallback tested.
    graph.start_node("mux", "mux", {"sources": ["a", "b"], "a.timeout": TIMEOUT, "b.timeout": 4 * TIMEOUT})
    graph.start_node("recorder", "recorder", {"out": str(out)})
    from std_msgs.msg import String

    from birotor.ros_util import RELIABLE

    probe = _Probe(graph.domain_id)  # type: ignore[attr-defined]  # joins before the run (see above)
    try:  # live selection on mux/select: to b and back to a
        select = probe.node.create_publisher(String, "mux/select", RELIABLE)
        assert probe.spin_until(lambda: select.get_subscription_count() >= 1, 30)
        graph.start_node("sim", "sim", {"mode": "realtime", "duration": 0.0, "wait_for_subscribers": 3,
                                        "wait_for_recorder": True, "settle_time": 0.5})
        assert probe.spin_until(lambda: graph.log("mux").rstrip().endswith("-> a"), 60), graph.log("mux")
        select.publish(String(data="b"))
        assert probe.spin_until(lambda: graph.log("mux").count("a -> b") == 1, 10), graph.log("mux")
        select.publish(String(data="a"))
        assert probe.spin_until(lambda: graph.log("mux").count("b -> a") == 1, 10), graph.log("mux")
        probe.spin_until(lambda: False, 0.3)
        graph.procs["a"].kill()  # the active controller dies
        assert probe.spin_until(lambda: graph.log("mux").count("a -> b") == 2, 10), graph.log("mux")
        # Past the mux's next periodic report (once a second of sim time, realtime): a wait of 0.5 s
        # here once ended the recording before any (a loaded host, 2026-12-17). Not by a /diagnostics
        # subscription of the probe: a probe subscribed to the sim's topics came with ~320 ms stalls
        # of its loop (tests/test_faults.py, controller_kills).
        probe.spin_until(lambda: False, 1.5)
    finally:
        probe.close()
    graph.procs["recorder"].send_signal(signal.SIGTERM)
    assert graph.procs["recorder"].wait(timeout=20) == 0
    run = read_run(out)
    assert not run.partial and run.rosbag2 is not None, run.problems
    assert graph.log("mux").count("a -> b") == 2  # the live selection, then the fall-back
    n = run.message_counts["/birotor/state"]
    # the fall-back costs about the source timeout (25 steps) of unanswered states (more on a busy machine)
    assert n > 50 and 0 <= n - run.message_counts["/birotor/cmd/thrust"] <= round(TIMEOUT / 0.01) + 25
    statuses = recorded_statuses(out, "mux", file_order=True)
    reasons = [d["reason"] for d in statuses if "reason" in d]  # the switch reports
    # In the run file. After the fallback only b answers: on a loaded host it was once silent for more
    # than its 0.25 s timeout during the recorder's drain (a fresh-clone run as a background job), which
    # adds "no source alive" and its revival ("selected", from None): load, not the switching tested.
    assert reasons[:4] == ["selected", "selected", "selected", "timeout fallback"], reasons
    assert all(r in ("no source alive", "selected") for r in reasons[4:]), reasons
    periodic = [d for d in statuses if "reason" not in d]  # once a second of sim time: how things stand
    assert periodic and periodic[0]["active"] == "a" and periodic[-1]["alive.a"] == "false", periodic
    assert np.all(np.isfinite(run.state.values))
    assert sim_diagnostics(out)[-1]["mode"] == "realtime"  # /diagnostics recorded too
    assert abs(run.state.values[-1, 1]) < 1.0  # b flies it: still hovering near the start, not falling


def test_lockstep_survives_a_late_reply_and_a_rejected_answer(graph: Graph) -> None:
    """A controller (this test) answers state 0.5 s only after the sim's lockstep timeout and
    answers state 0.3 s with NaN: one late step, one stale reply, one rejection, and every
    other step answered in time: the pairing did not shift."""
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from birotor.ros_util import RELIABLE, stamp_ns
    from controller_nodes.pd import PDController
    from sim_node import ros_messages as rm
    from sim_node.params import VehicleParams

    # lockstep_timeout: the one late step waits it out; every other answer comes from this (pytest) process,
    # which a loaded machine may stall for a few hundred ms.
    graph.start_node("sim", "sim", {"mode": "lockstep", "duration": 1.0, "wait_for_subscribers": 1,
                                    "lockstep_timeout": 2.0, "exit_when_done": True, "settle_time": 1.5})
    probe = _Probe(graph.domain_id)  # type: ignore[attr-defined]
    vehicle = VehicleParams.no_tail()
    pd = PDController(vehicle)
    held: list[Float64MultiArray] = []
    diags: list[dict[str, str]] = []
    try:
        pub = probe.node.create_publisher(Float64MultiArray, "cmd/thrust", RELIABLE)

        answers = _Answering()

        def answer(msg: JointState) -> None:
            t = stamp_ns(msg.header.stamp)
            if not answers(t):  # state 0 re-published until answered (sim_node.node)
                return
            cmd = tag_thrust(rm.thrust_cmd_msg(pd.compute(rm.state_from_msg(vehicle, msg))), t)
            if held:  # the late answer goes out after the sim moved on (it is stale now)
                pub.publish(held.pop())
            if t == 500_000_000:
                held.append(cmd)
                return
            if t == 300_000_000:
                cmd.data = [math.nan, 1.0]
            pub.publish(cmd)

        probe.node.create_subscription(JointState, "state", answer, RELIABLE)
        probe.node.create_subscription(
            DiagnosticArray, "/diagnostics",
            lambda m: diags.extend({kv.key: kv.value for kv in s.values} for s in m.status), RELIABLE)
        assert probe.spin_until(lambda: bool(diags) and diags[-1]["state"] == "finished", 60), graph.log("sim")
    finally:
        probe.close()
    final = diags[-1]
    assert final["steps"] == "100"
    assert (final["late_steps"], final["stale_replies"], final["rejected_commands"]) == ("1", "1", "1"), final
    assert graph.wait("sim", 10) == 0


def test_a_controller_subscribes_to_the_state_only_once_its_answers_have_a_reader(graph: Graph) -> None:
    """``wait_for_subscribers`` (default 1): the controller's state subscription appears only once its
    command writer has matched a reader, so a sim waiting for its state subscribers cannot start
    before the first answer has somewhere to go."""
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from birotor.ros_util import RELIABLE

    graph.start_node("controller", "pd", {"use_sim_time": True, "output": "controllers/pd/cmd"})
    probe = _Probe(graph.domain_id)  # type: ignore[attr-defined]
    try:
        state = probe.node.create_publisher(JointState, "state", RELIABLE)
        assert probe.spin_until(lambda: "pd controller" in graph.log("pd"), 30), graph.log("pd")
        assert probe.spin_until(lambda: probe.node.count_publishers("/birotor/controllers/pd/cmd/thrust") >= 1, 30)
        probe.spin_until(lambda: False, 1.0)  # discovery has had its time: still no state subscriber
        assert state.get_subscription_count() == 0
        probe.node.create_subscription(Float64MultiArray, "controllers/pd/cmd/thrust", lambda m: None, RELIABLE)
        assert probe.spin_until(lambda: state.get_subscription_count() == 1, 30), graph.log("pd")
    finally:
        probe.close()


@pytest.mark.parametrize("wait_for_subscribers", [0, 1])
def test_a_first_answer_before_the_reader_matched_still_arrives(graph: Graph, wait_for_subscribers: int) -> None:
    """The start-up race, staged: the controller answers state 0 while the mux's output has no
    reader (as when its writer has not yet matched the sim's or the recorder's reader: a sample
    written then is gone). The probe subscribes to ``cmd/thrust`` later. With ``wait_for_subscribers``
    1 the mux holds the answer until its output matched that reader and forwards it then (state 0
    is not re-published, so no retry can bring it); with 0 (a hand-started mux) the answer is lost,
    the probe keeps re-publishing state 0 as the sim does, and the controller's retry
    (START_RETRY_S after its answer), forwarded by the mux, brings it, not the sim's 10 s wait."""
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, String

    from birotor.ros_util import LATCHED, RELIABLE
    from controller_nodes.answering import START_RETRY_S
    from sim_node import ros_messages as rm
    from sim_node.params import VehicleParams

    graph.start_node("controller", "pd", {"use_sim_time": True, "output": "controllers/pd/cmd"})
    graph.start_node("mux", "mux", {"sources": ["pd"], "wait_for_subscribers": wait_for_subscribers})
    probe = _Probe(graph.domain_id)  # type: ignore[attr-defined]
    answers: list[float] = []  # when the controller's answers to state 0 came
    forwarded: list[tuple[int | None, int]] = []  # (tag, controller answers so far)
    try:
        vehicle = VehicleParams.no_tail()
        state0 = rm.state_msg(vehicle, 0, np.array([2.0, 0.0, 0.0, 0.0, 0.0, 0.0]), np.zeros(3))
        pub = probe.node.create_publisher(JointState, "state", RELIABLE)
        answer_sub = probe.node.create_subscription(Float64MultiArray, "controllers/pd/cmd/thrust",
                                                    lambda m: answers.append(time.monotonic()), RELIABLE)
        assert probe.spin_until(lambda: pub.get_subscription_count() >= 1, 30), graph.log("pd")
        assert probe.spin_until(lambda: probe.node.count_publishers("/birotor/cmd/thrust") >= 1, 30), graph.log("mux")
        assert probe.spin_until(lambda: answer_sub.get_publisher_count() >= 1, 30), graph.log("pd")
        # The controller's writer matches the probe's reader a moment after the probe sees it (discovery
        # completes on each side on its own; state 0 is published once, so its answer must not be missed).
        probe.spin_until(lambda: False, 2.0)
        pub.publish(state0)
        assert probe.spin_until(lambda: bool(answers), 10), graph.log("pd")
        if not wait_for_subscribers:  # the mux has taken the answer and forwarded it (to no one) before the
            # probe subscribes: on a loaded machine its delivery to the mux could lag past the subscription
            active: list[str] = []
            probe.node.create_subscription(String, "mux/active", lambda m: active.append(m.data), LATCHED)
            assert probe.spin_until(lambda: "pd" in active, 10), graph.log("mux")
        probe.spin_until(lambda: False, 0.2)
        assert len(answers) == 1  # forwarded by the mux to no one (lost), or held
        sub = probe.node.create_subscription(Float64MultiArray, "cmd/thrust",
                                             lambda m: forwarded.append((thrust_tag(m), len(answers))), RELIABLE)
        assert probe.spin_until(lambda: sub.get_publisher_count() >= 1, 10)
        start = time.monotonic()
        while not forwarded and time.monotonic() - start < 5.0:
            if not wait_for_subscribers:  # as the sim does (REPUBLISH_S); held, the answer needs no retry
                pub.publish(state0)
            probe.spin_until(lambda: bool(forwarded), 0.05)
    finally:
        probe.close()
    assert [tag for tag, _ in forwarded[:1]] == [0], (forwarded, graph.log("pd"), graph.log("mux"))
    if wait_for_subscribers:
        assert forwarded[0][1] == 1, (forwarded, answers)  # the held first answer, no retry
    else:
        assert forwarded[0][1] >= 2, (forwarded, answers)  # the retry
        assert np.diff(answers).min() >= START_RETRY_S - 0.05, answers  # one retry a START_RETRY_S at most


@pytest.mark.parametrize("wait_for_recorder", [False, True])
def test_the_mux_holds_its_first_reports_until_diagnostics_has_a_reader(graph: Graph, wait_for_recorder: bool) -> None:
    """``wait_for_recorder``: the mux's first forward also waits until ``/diagnostics`` has matched a
    reader besides the mux's own (the recorder's), and the reports made meanwhile, the first switch
    among them, are sent then. Without it a reader that matched late (as a recorder's once did, 1 in
    18 flights) never gets them. The probe reads ``cmd/thrust`` from the start and ``/diagnostics``
    only after a second of the answer to state 0 being held (or forwarded)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from birotor.ros_util import RELIABLE
    from sim_node import ros_messages as rm
    from sim_node.params import VehicleParams

    graph.start_node("controller", "pd", {"use_sim_time": True, "output": "controllers/pd/cmd"})
    graph.start_node("mux", "mux", {"sources": ["pd"], "wait_for_subscribers": 1,
                                    "wait_for_recorder": wait_for_recorder})
    probe = _Probe(graph.domain_id)  # type: ignore[attr-defined]
    answers: list[float] = []
    forwarded: list[int | None] = []
    reports: list[tuple[str, dict[str, str]]] = []  # the mux's (message, values), as they came

    def on_diagnostics(msg: DiagnosticArray) -> None:
        reports.extend((s.message, {kv.key: kv.value for kv in s.values}) for s in msg.status
                       if s.name.endswith("mux"))

    try:
        state0 = rm.state_msg(VehicleParams.no_tail(), 0, np.array([2.0, 0.0, 0.0, 0.0, 0.0, 0.0]), np.zeros(3))
        pub = probe.node.create_publisher(JointState, "state", RELIABLE)
        probe.node.create_subscription(Float64MultiArray, "controllers/pd/cmd/thrust",
                                       lambda m: answers.append(time.monotonic()), RELIABLE)
        sub = probe.node.create_subscription(Float64MultiArray, "cmd/thrust",
                                             lambda m: forwarded.append(thrust_tag(m)), RELIABLE)
        assert probe.spin_until(lambda: pub.get_subscription_count() >= 1, 30), graph.log("pd")
        assert probe.spin_until(lambda: sub.get_publisher_count() >= 1, 30), graph.log("mux")
        # The writers match the probe's readers a moment after the probe sees them (each side on its own):
        # state 0 is published once, so neither its answer nor its forward may be missed.
        probe.spin_until(lambda: False, 2.0)
        pub.publish(state0)
        assert probe.spin_until(lambda: bool(answers), 10), graph.log("pd")
        if wait_for_recorder:
            probe.spin_until(lambda: False, 1.0)  # held: nothing forwarded while /diagnostics has no reader
            assert forwarded == [], (forwarded, graph.log("mux"))
        else:
            assert probe.spin_until(lambda: bool(forwarded), 10), graph.log("mux")
            assert forwarded == [0], (forwarded, graph.log("mux"))
            probe.spin_until(lambda: False, 2.0)  # the switch's report goes out (to no reader) meanwhile
        probe.node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, RELIABLE)
        if wait_for_recorder:
            assert probe.spin_until(lambda: bool(forwarded) and bool(reports), 10), (forwarded, graph.log("mux"))
        probe.spin_until(lambda: False, 0.5)
    finally:
        probe.close()
    assert forwarded == [0], (forwarded, answers)  # one answer to state 0, no retry needed
    switches = [m for m, v in reports if "reason" in v]
    if wait_for_recorder:
        # held, then sent in the order made (then, with no more states, the source times out)
        assert reports[0][0] == "None -> pd: selected" and switches[0] == reports[0][0], reports
    else:
        assert "None -> pd: selected" not in switches, reports  # made before the probe read /diagnostics: gone


def test_reset_service_restarts_the_run(graph: Graph) -> None:
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger

    from birotor.ros_util import RELIABLE, stamp_ns
    from controller_nodes.pd import PDController
    from sim_node import ros_messages as rm
    from sim_node.params import VehicleParams

    graph.start_node("sim", "sim", {"duration": 0.1, "wait_for_subscribers": 1, "start": [1.0, 0.5],
                                    "settle_time": 1.5})  # the probe's writer matched the sim's reader
    probe = _Probe(graph.domain_id)  # type: ignore[attr-defined]
    vehicle = VehicleParams.no_tail()
    pd = PDController(vehicle)
    stamps: list[int] = []
    first: list[np.ndarray] = []
    try:
        pub = probe.node.create_publisher(Float64MultiArray, "cmd/thrust", RELIABLE)

        answers = _Answering()

        def answer(msg: JointState) -> None:
            t = stamp_ns(msg.header.stamp)
            if not answers(t):  # state 0 re-published until answered (sim_node.node)
                return
            state = rm.state_from_msg(vehicle, msg)
            if not stamps or stamps[-1] != t:  # (a retried answer: the same state)
                stamps.append(t)
                if t == 0:
                    first.append(state)
            pub.publish(tag_thrust(rm.thrust_cmd_msg(pd.compute(state)), t))

        client = probe.node.create_client(Trigger, "reset")
        assert client.wait_for_service(timeout_sec=20)
        # A reset before the run (idempotent, so _call may send it again) first: the service's answers are
        # known to reach this client before the reset that counts, which must not be sent twice.
        assert "not started" in _call(probe, client, Trigger.Request()).result().message
        probe.node.create_subscription(JointState, "state", answer, RELIABLE)  # the run starts with it
        assert probe.spin_until(lambda: len(stamps) == 11, 60), graph.log("sim")
        future = client.call_async(Trigger.Request())
        assert probe.spin_until(lambda: future.done() and len(stamps) == 22, 30), stamps
        assert future.result().success
    finally:
        probe.close()
    assert stamps == [k * 10_000_000 for k in range(11)] * 2
    np.testing.assert_array_equal(first[0], first[1])
    assert first[0][:2].tolist() == [1.0, 0.5]


def test_fly_interrupted_leaves_no_process_behind(tmp_path: Path) -> None:
    """SIGINT stops the flight, its nodes and keeps what was recorded; also for a fly started with
    SIGINT ignored, as a script's background job (``birotor fly ... &``) is (Python then keeps it
    ignored unless told otherwise: this test once flew its whole 60 s, run from such a job)."""
    logs = tmp_path / "flylogs"
    proc = subprocess.Popen([sys.executable, "-m", "birotor.cli", "fly", "--duration", "60", "--mode", "realtime",
                             "--out", str(tmp_path / "run.mcap"), "--logs", str(logs)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and "running realtime" not in _read(logs / "sim.log"):
            time.sleep(0.1)
        time.sleep(1.0)
        assert processes_mentioning(logs), "the graph did not start"
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:  # (once: the ignored SIGINT above) should it hang again, say where
            report = _hang_report(proc.pid, logs)
            proc.send_signal(signal.SIGUSR1)  # birotor.cli: every thread's Python stack to stderr
            try:
                _, err = proc.communicate(timeout=3)
            except subprocess.TimeoutExpired as exc:
                raw = exc.stderr or ""
                err = raw.decode(errors="replace") if isinstance(raw, bytes) else raw
            pytest.fail(f"fly did not end within 60 s of SIGINT:\n{report}\n--- fly's stderr:\n{err[-6000:]}")
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err
    assert not processes_mentioning(logs)
    run = read_run(tmp_path / "run.mcap")  # the recorder finished what it had
    assert not run.partial and len(run.state) > 0


def _hang_report(pid: int, logs: Path) -> str:
    """A hung process's state, its threads' kernel wait channels, its children and the nodes' last log lines."""
    lines = []
    for name in ("status", "wchan"):
        text = _read(Path(f"/proc/{pid}/{name}"))
        lines.append(f"{name}: " + " ".join(ln for ln in text.splitlines() if name == "wchan" or
                                            ln.startswith(("State", "Threads"))))
    for task in sorted(Path(f"/proc/{pid}/task").glob("*")):
        lines.append(f"thread {task.name} {_read(task / 'comm').strip()}: {_read(task / 'wchan')}")
    lines.append(f"processes of the graph alive: {processes_mentioning(logs)}")
    for log in sorted(logs.glob("*.log")):
        lines += [f"--- {log.name}", *_read(log).splitlines()[-5:]]
    return "\n".join(lines)


def _read(path: Path) -> str:
    try:
        return path.read_text(errors="replace")
    except OSError:
        return ""


def test_a_reset_before_the_run_starts_changes_nothing(graph: Graph) -> None:
    """A reset while the sim still waits for the graph is answered and leaves the start alone
    (it used to publish state 0 early: the run's own state 0 then went unanswered as a repeat,
    and the run began ~11 s later with a late step and a motor cut)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger

    from birotor.ros_util import RELIABLE, stamp_ns
    from controller_nodes.pd import PDController
    from sim_node import ros_messages as rm
    from sim_node.params import VehicleParams

    graph.start_node("sim", "sim", {"duration": 0.1, "wait_for_subscribers": 2, "start": [1.0, 0.5],
                                    "settle_time": 1.5})
    probe = _Probe(graph.domain_id)  # type: ignore[attr-defined]
    vehicle = VehicleParams.no_tail()
    pd = PDController(vehicle)
    stamps: list[int] = []
    diags: list[dict[str, str]] = []
    try:
        pub = probe.node.create_publisher(Float64MultiArray, "cmd/thrust", RELIABLE)

        answers = _Answering()

        def answer(msg: JointState) -> None:
            t = stamp_ns(msg.header.stamp)
            if not answers(t):  # state 0 re-published until answered (sim_node.node)
                return
            if not stamps or stamps[-1] != t:  # (a retried answer: the same state)
                stamps.append(t)
            pub.publish(tag_thrust(rm.thrust_cmd_msg(pd.compute(rm.state_from_msg(vehicle, msg))), t))

        probe.node.create_subscription(JointState, "state", answer, RELIABLE)
        probe.node.create_subscription(
            DiagnosticArray, "/diagnostics",
            lambda m: diags.extend({kv.key: kv.value for kv in s.values} for s in m.status if s.name.endswith("sim")),
            RELIABLE)
        client = probe.node.create_client(Trigger, "reset")
        assert client.wait_for_service(timeout_sec=20)
        future = _call(probe, client, Trigger.Request())  # idempotent before the run
        assert future.result().success and "not started" in future.result().message
        assert not stamps  # nothing published before the run
        probe.node.create_subscription(JointState, "state", lambda _m: None, RELIABLE)  # the second subscriber
        assert probe.spin_until(lambda: bool(diags) and diags[-1]["state"] == "finished", 60), graph.log("sim")
    finally:
        probe.close()
    assert stamps[:11] == [k * 10_000_000 for k in range(11)], stamps
    assert (diags[-1]["late_steps"], diags[-1]["motor_cut_steps"]) == ("0", "0"), diags[-1]


class _Answering:
    """Which states a probe answers, as the graph's controllers do (controller_nodes.answering): each state
    once, and a state 0 the sim still re-publishes again only START_RETRY_S after the last answer (that one
    may have been lost: the sim starts as soon as it sees the probe, before the probe's writer may reach it)."""

    def __init__(self) -> None:
        self.last: int | None = None
        self.at = 0.0

    def __call__(self, t: int) -> bool:
        from controller_nodes.answering import START_RETRY_S

        now = time.monotonic()
        if t == self.last and now - self.at < START_RETRY_S:
            return False
        self.last, self.at = t, now
        return True


def _call(probe: _Probe, client, request, attempts: int = 3):
    """A service call that is sent again when its answer does not come within 5 s: wait_for_service sees the
    server's request reader only, and an answer sent before the server's response writer matched the
    client's reader is lost (rclpy's known start-up race; failed once in a fresh clone beside another job).
    Only idempotent calls go through it (a get, a describe, a refused set, a reset before the run)."""
    for _ in range(attempts):
        future = client.call_async(request)
        if probe.spin_until(future.done, 5):
            return future
        client.remove_pending_request(future)
    raise AssertionError(f"no answer from {client.service_name} in {attempts} calls")


def test_parameters_are_readable_and_read_only_and_sim_time_needs_no_clock_subscription(graph: Graph) -> None:
    """ros2 param get/list/dump work (the parameter services); a set is refused, not accepted and
    ignored (the nodes read their parameters once); with use_sim_time rclpy's /clock subscription
    is dropped (birotor.ros_util.SimClock: the node sets its clock from its own stamps)."""
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import DescribeParameters, GetParameters, SetParameters

    graph.start_node("sim", "sim", {"use_sim_time": True, "mode": "realtime", "duration": 0.0,
                                    "wait_for_subscribers": 0, "wait_for_recorder": False})
    probe = _Probe(graph.domain_id)  # type: ignore[attr-defined]
    try:
        get = probe.node.create_client(GetParameters, "sim/get_parameters")
        put = probe.node.create_client(SetParameters, "sim/set_parameters")
        assert get.wait_for_service(timeout_sec=30) and put.wait_for_service(timeout_sec=10)
        future = _call(probe, get, GetParameters.Request(names=["mode", "use_sim_time", "command_timeout"]))
        mode, sim_time, timeout = future.result().values
        assert (mode.string_value, sim_time.bool_value, timeout.double_value) == ("realtime", True, 0.1)
        value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value="lockstep")
        future = _call(probe, put, SetParameters.Request(parameters=[ParameterMsg(name="mode", value=value)]))
        (result,) = future.result().results
        assert not result.successful and "read-only" in result.reason, result
        describe = probe.node.create_client(DescribeParameters, "sim/describe_parameters")
        assert describe.wait_for_service(timeout_sec=10)
        future = _call(probe, describe, DescribeParameters.Request(names=["command_timeout"]))
        (descriptor,) = future.result().descriptors  # ros2 param describe
        assert descriptor.read_only and "cuts the motors" in descriptor.description, descriptor
        # The graph cache learns a node's endpoints a moment after its services answer (seen once in a
        # fresh clone: NodeNameNonExistentError): wait until it lists the sim's command subscription.
        subs: dict[str, list[str]] = {}

        def sim_subscriptions_known() -> bool:
            try:
                subs.update(probe.node.get_subscriber_names_and_types_by_node("sim", "/birotor"))
            except Exception:  # rclpy's NodeNameNonExistentError: not in this participant's cache yet
                return False
            return "/birotor/cmd/thrust" in subs

        assert probe.spin_until(sim_subscriptions_known, 10), subs
        assert "/clock" not in subs, subs  # no /clock subscription of its own
    finally:
        probe.close()


def test_sim_clock_sets_the_node_clock_without_a_clock_subscription() -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from birotor.ros_util import SimClock

    context = Context()
    rclpy.init(context=context, domain_id=free_domain_id())
    try:
        for use_sim_time in (True, False):
            node = rclpy.create_node("n", context=context,
                                     parameter_overrides=[Parameter("use_sim_time", value=use_sim_time)])
            clock = SimClock(node)
            clock.set(1_230_000_000)
            topics = [s.topic_name for s in node.subscriptions]
            if use_sim_time:
                assert node.get_clock().now().nanoseconds == 1_230_000_000 and "/clock" not in topics
                clock.set(1_280_000_000)  # within 0.1 s of sim time: not moved (a set costs ~6 us)
                assert node.get_clock().now().nanoseconds == 1_230_000_000
                clock.set(1_000_000)  # backwards (a reset): at once
                assert node.get_clock().now().nanoseconds == 1_000_000
                (result,) = node.set_parameters([Parameter("use_sim_time", value=False)])
                assert not result.successful and "fixed at start-up" in result.reason
            else:
                assert not clock.active and node.get_clock().now().nanoseconds > 10**18  # wall time
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_the_mux_takes_twist_mux_parameters_and_qos_overrides_are_refused_by_name() -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from birotor.ros_util import check_parameters
    from controller_nodes.mux import config_from_parameters

    context = Context()
    rclpy.init(context=context, domain_id=free_domain_id())
    try:
        twist_mux = [Parameter(f"topics.{key}", value=value) for key, value in (
            ("joystick.topic", "teleop/cmd"), ("joystick.priority", 100),
            ("auto.topic", "controllers/pd/cmd"), ("auto.priority", 10), ("auto.timeout", 0.25))]
        node = rclpy.create_node("mux", context=context, parameter_overrides=twist_mux)
        cfg = config_from_parameters(node)
        check_parameters(node)
        assert [(s.name, s.topic, s.priority, s.timeout) for s in cfg.sources] == [
            ("joystick", "teleop/cmd", 100, 0.5), ("auto", "controllers/pd/cmd", 10, 0.25)]
        assert cfg.by_priority() == ["joystick", "auto"]
        node.destroy_node()
        both = rclpy.create_node("mux", context=context,
                                 parameter_overrides=[*twist_mux, Parameter("sources", value=["auto"])])
        with pytest.raises(ValueError, match="not both"):
            config_from_parameters(both)
        both.destroy_node()
        qos = rclpy.create_node("mux", context=context, parameter_overrides=[
            Parameter("qos_overrides./birotor/cmd/thrust.publisher.depth", value=5)])
        config_from_parameters(qos)
        with pytest.raises(ValueError, match="takes no QoS overrides"):
            check_parameters(qos)
        qos.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
