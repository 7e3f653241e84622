"""A node's start-up: what refuses it is one line and exit 2 with nothing touched, ``--help`` starts
no ROS, parameters are checked (topic names, types, the start's box) before anything is created, the
launch files refuse an argument they do not declare, config/birotor.yaml lists every parameter.

The refused starts run the nodes as real processes (``birotor node ...``, each on its own free
ROS_DOMAIN_ID, this host only): about half a second each, none gets as far as the DDS graph.
"""

from __future__ import annotations

import importlib.util
import signal
import subprocess
import sys
import textwrap
import time
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from birotor.graph import free_domain_id, graph_env

pytestmark = [pytest.mark.ros, pytest.mark.timeout(120)]

ROOT = Path(__file__).resolve().parents[1]
BRINGUP = ROOT / "ros_pkgs" / "birotor_bringup"
WHAT = {"sim": "sim node", "controller": "controller node", "mux": "command mux", "recorder": "recorder node",
        "ping": "ping", "pong": "pong"}
MODULES = {"sim": "sim_node.node", "controller": "controller_nodes.node", "mux": "controller_nodes.mux",
           "recorder": "runlog.recorder_node"}


def _node(*argv: str, cwd: Path | None = None, timeout: float = 30) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "birotor.cli", "node", *argv], capture_output=True, text=True,
                          timeout=timeout, env=graph_env(free_domain_id()), cwd=cwd)


def _refused(proc: subprocess.CompletedProcess[str], which: str, message: str) -> None:
    """Exit 2, and stderr is exactly one line: '<node>: error: ...' naming ``message``."""
    err = proc.stderr
    assert proc.returncode == 2, (proc.returncode, err[-3000:])
    assert "Traceback" not in err, err[-3000:]
    assert err.count("\n") == 1 and err.startswith(f"{WHAT[which]}: error: "), err
    assert message in err, err


# --- refused starts: rcl's and rclpy's errors, the nodes' own ----------------------------------------
@pytest.mark.parametrize(("which", "ros_args", "message"), [
    # rcl cannot parse the arguments (rclpy.init: RCLError); its own log line is not repeated
    ("sim", ["-p", "vehicle_json:={bad"], "Couldn't parse parameter override rule: '-p vehicle_json:={bad'"),
    ("sim", ["-p", "start:=[1,2.5]"], "Sequence should be of same type"),
    ("sim", ["--params-file", "/nonexistent.yaml"], "Couldn't parse params file: '--params-file /nonexistent.yaml'"),
    ("sim", ["-r", "__ns:="], "Couldn't parse remap rule: '-r __ns:='"),
    # rclpy's UnknownROSArgsError (its message was the bare list, with a traceback)
    ("sim", ["--bogus", "x"], "unknown ROS argument(s) after --ros-args: --bogus, x (those rcl takes: -p"),
    ("ping", ["--bogus"], "unknown ROS argument(s) after --ros-args: --bogus"),
    # ping and pong (bench loop's ends) start through node_main like the others
    ("ping", ["-p", "count:=abc"], "parameter 'count' to 'abc' of type 'STRING', expecting type 'INTEGER'"),
    ("ping", ["-p", "count:=0"], "count must be an integer >= 1 (round trips measured), got 0"),
    ("pong", ["-p", "cont:=3"], "unknown parameter cont"),
    # rclpy refuses while the node is built (InvalidParameterTypeException)
    ("sim", ["-p", "use_sim_time:=1"], "parameter 'use_sim_time' to '1' of type 'INTEGER', expecting type 'BOOL'"),
    # the start's box (SimNodeConfig): the run would end at its first step
    ("sim", ["-p", "start:=[100.0,0.0]"], "the start (100, 0) is outside the box of +-5 m in x and in y"),
    ("sim", ["-p", "mode:=true"], "parameter mode must be a string, got True"),
    # topic names rclpy would refuse (InvalidTopicNameException), and the two outputs agree: relative
    ("controller", ["-p", "output:=1cmd"], "parameter output: '1cmd' is not a valid topic prefix (topic name token "
                                           "must not start with a number: '1cmd/thrust')"),
    ("controller", ["-p", "output:=cmd//x"], "parameter output: 'cmd//x' is not a valid topic prefix"),
    ("controller", ["-p", "output:=/cmd"], "output must be a relative topic prefix such as 'cmd', got '/cmd'"),
    ("controller", ["-p", "output:=true"], "parameter output must be a string, got True (YAML reads true as a "
                                           "boolean; quote it for the text: -p \"output:='true'\")"),
    ("controller", ["-p", "gains_file:=5"], "parameter gains_file must be a string, got 5"),
    ("mux", ["-p", "sources:=['9x']"], "parameter 9x.topic: 'controllers/9x/cmd' is not a valid topic prefix"),
    ("mux", ["-p", "sources:=['a b']"], "parameter a b.topic: 'controllers/a b/cmd' is not a valid topic prefix"),
    ("mux", ["-p", "pd.topic:=9bad"], "parameter pd.topic: '9bad' is not a valid topic prefix"),
    ("mux", ["-p", "output:=2cmd"], "parameter output: '2cmd' is not a valid topic prefix"),
    ("mux", ["-p", "output:=/cmd"], "output must be a relative topic prefix such as 'cmd', got '/cmd'"),
    ("mux", ["-p", "output:=''"], "output must be a relative topic prefix such as 'cmd', got ''"),  # else "/thrust"
    ("controller", ["-p", "output:=''"], "output must be a relative topic prefix such as 'cmd', got ''"),
    ("mux", ["-p", "sources:=[]"], "parameter sources must name at least one source"),
    ("mux", ["-p", "select:=5"], "parameter select must be a string, got 5"),
    ("mux", ["-p", "pd.topic:=true"], "parameter pd.topic must be a string, got True"),
    ("recorder", [], "parameter out (the run file) is required"),
    ("recorder", ["-p", "out:=x.mcap", "-p", "metadata_json:=7"], "parameter metadata_json must be a string, got 7"),
])
def test_a_refused_start_is_one_line_and_exit_2(which: str, ros_args: list[str], message: str,
                                                 tmp_path: Path) -> None:
    proc = _node(which, "--ros-args", *ros_args, cwd=tmp_path)  # a node waiting for a graph would time out
    _refused(proc, which, message)  # one line: nothing logged about waiting before it
    assert not list(tmp_path.iterdir())  # nothing created (the recorder's x.mcap)


@pytest.mark.parametrize(("text", "message"), [
    ("a: [1\n", "Couldn't parse params file"),
    ("/**:\n  ros__parameters:\n    start: [1.0\n", "Couldn't parse params file"),
    ("mode: realtime\n", "Cannot have a value before ros__parameters"),  # not the ros__parameters layout
])
def test_a_params_file_rcl_cannot_read_is_one_line_and_exit_2(tmp_path: Path, text: str, message: str) -> None:
    params = tmp_path / "params.yaml"
    params.write_text(text)
    _refused(_node("sim", "--ros-args", "--params-file", str(params)), "sim", message)


def _script(body: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(body)], capture_output=True, text=True,
                          timeout=60, env=graph_env(free_domain_id()), cwd=ROOT)


PROBE = """
    import sys
    from rclpy.node import Node
    from birotor import ros_util

    class Probe(Node):
        def __init__(self):
            super().__init__("startup_probe")
            if {bug}:
                raise TypeError("a bug, not a bad parameter")

        def run(self):
            return 0

        def close(self):
            print("closed", flush=True)

    print(ros_util.node_main(Probe, ["probe", "--ros-args", "-p", "typo:=1"], "probe node"), flush=True)
"""


def test_a_refused_node_is_not_closed_and_an_unexpected_error_keeps_its_traceback() -> None:
    proc = _script(PROBE.format(bug=False))
    # the misspelled parameter: refused (2), and close() (where the recorder finishes its file) never ran
    assert proc.returncode == 0 and proc.stdout.splitlines() == ["2"], (proc.stdout, proc.stderr)
    assert proc.stderr == "probe node: error: unknown parameter typo (this node's parameters: " \
                          "use_sim_time)\n", proc.stderr  # (not rclpy's own start_type_description_service)
    proc = _script(PROBE.format(bug=True))  # not a start-up error of rcl's or ours: a bug, with its traceback
    assert proc.returncode == 1 and proc.stdout == "", proc.stdout
    assert "Traceback" in proc.stderr and "TypeError: a bug, not a bad parameter" in proc.stderr


# --- the recorder never touches its file on a refused start, and never replaces a run -------------------
def test_a_refused_recorder_leaves_an_existing_run_as_it_was(tmp_path: Path) -> None:
    keep = tmp_path / "keep.mcap"
    content = b"\x89MCAP0\r\n" + bytes(range(256)) * 180  # ~46 KB of a run
    keep.write_bytes(content)
    # the typo first (the reviewer's case: named before anything else), then a valid start into the existing file
    for extra, message in ((["-p", "wait_for_publisher:=false"], "unknown parameter wait_for_publisher"),
                           ([], "keep.mcap exists (46088 bytes): the recorder never replaces a file")):
        proc = _node("recorder", "--ros-args", "-p", "out:=keep.mcap", *extra, cwd=tmp_path)
        _refused(proc, "recorder", message)
        assert "wrote" not in proc.stderr and keep.read_bytes() == content
    # a misspelled out (output:=) is named as such, not as a missing out
    proc = _node("recorder", "--ros-args", "-p", "output:=x.mcap", cwd=tmp_path)
    _refused(proc, "recorder", "unknown parameter output")
    assert not (tmp_path / "x.mcap").exists()
    fresh = tmp_path / "fresh.mcap"
    proc = _node("recorder", "--ros-args", "-p", f"out:={fresh}", "-p", "wait_for_publisher:=false", cwd=tmp_path)
    _refused(proc, "recorder", "unknown parameter wait_for_publisher")
    assert not fresh.exists()


@pytest.mark.parametrize("claimed", [True, False])
def test_the_recorder_writes_into_an_empty_claimed_file_or_creates_its_own(tmp_path: Path, claimed: bool) -> None:
    """birotor fly creates RUN.mcap.part empty and exclusively before the recorder starts (claim_recording):
    the recorder takes it; a name that does not exist (the launch files') it creates itself."""
    from mcap.reader import make_reader

    out = tmp_path / ("run.mcap.part" if claimed else "run.mcap")
    if claimed:
        out.touch()
    proc = subprocess.Popen([sys.executable, "-m", "birotor.cli", "node", "recorder", "--ros-args", "-p",
                             f"out:={out}", "-p", "wait_for_publishers:=false"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=graph_env(free_domain_id()))
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and proc.poll() is None and not (out.exists() and out.stat().st_size):
            time.sleep(0.02)
        assert out.exists() and out.stat().st_size > 0, proc.stderr.read() if proc.poll() is not None else ""
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert f"recorder: wrote {out}" in err and "Traceback" not in err, err
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None  # closed properly


# --- --help: usage and parameters, no ROS ---------------------------------------------------------------------
@pytest.mark.parametrize(("which", "names"), [
    ("sim", ["start", "command_timeout", "realtime_priority", "use_sim_time"]),
    ("controller", ["output", "realtime_priority", "dt", "goal"]),
    ("mux", ["sources", "pd.topic", "select", "output"]),
    ("recorder", ["out", "metadata_file", "nice"]),
    ("ping", ["count"]),
    ("pong", ["count"]),
])
@pytest.mark.parametrize("flag", ["--help", "-h"])
def test_help_prints_the_parameters_without_starting_ros(which: str, names: list[str], flag: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "birotor.cli", "node", which, flag], capture_output=True,
                          text=True, timeout=30, env=graph_env(free_domain_id()))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"usage: birotor node {which} "), proc.stdout
    parameter_lines = [line.split()[0] for line in proc.stdout.splitlines() if line.startswith("  ")]
    assert set(names) <= set(parameter_lines), proc.stdout
    assert proc.stderr == ""  # no rcl, no DDS: nothing logged
    if which == "recorder":
        assert "(parameter out (the run file) is required)" in proc.stdout


@pytest.mark.parametrize("module", ["sim_node.node", "controller_nodes.node", "controller_nodes.mux",
                                    "runlog.recorder_node"])
def test_every_parameter_has_a_description(module: str) -> None:
    """What ``ros2 param describe`` shows (ParameterDescriptor.description), and --help beside each default."""
    import importlib

    from birotor.ros_util import DeclaredParameters, node_usage

    declared = DeclaredParameters()
    try:
        importlib.import_module(module).config_from_parameters(declared)
    except ValueError:  # the recorder's out is required: declared all the same
        pass
    empty = [name for name, text in declared.descriptions.items() if not text.strip()]
    assert not empty and len(declared.descriptions) == len(declared.declared) > 5, (empty, declared.descriptions)
    usage = node_usage(module, "x")
    for name, text in declared.descriptions.items():
        (line,) = [line for line in usage.splitlines() if line.split()[:1] == [name]]
        assert line.endswith(text), line


def test_help_of_an_installed_executable_and_after_ros_args() -> None:
    """ros_pkgs' executables call main() with sys.argv (ros2 run birotor_sim sim_node --help); after
    --ros-args a --help is rcl's, not ours."""
    proc = _script("""
        import sys
        import rclpy
        from sim_node.node import main

        sys.argv = ["/install/birotor_sim/lib/birotor_sim/sim_node", "--help"]
        code = main()
        print("rclpy initialized:", rclpy.ok(), "code:", code)
    """)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: sim_node [-h] [--ros-args"), proc.stdout
    assert "rclpy initialized: False code: 0" in proc.stdout
    from birotor.ros_util import wants_help

    assert wants_help(["x", "--help"]) and wants_help(["x", "-h", "--ros-args", "-p", "a:=1"])
    assert not wants_help(["x", "--ros-args", "--help"]) and not wants_help(["x"])


# --- parameters: types, the mux's live select, topics ---------------------------------------------------------
def test_as_str_refuses_what_is_not_a_string() -> None:
    from birotor.ros_util import as_str

    assert as_str("cmd", "output") == "cmd" and as_str("", "gains_file") == ""
    for value, words in ((True, "YAML reads true as a boolean"), (5, "YAML reads 5 as an integer"),
                         (2.5, "as a number"), (None, "got None"), (["a"], "got ['a']")):
        with pytest.raises(ValueError, match="parameter output must be a string") as err:
            as_str(value, "output")
        assert words in str(err.value)


@pytest.fixture
def context() -> Iterator[Any]:
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, domain_id=free_domain_id())
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


def test_the_mux_refuses_a_select_that_is_not_a_string(context: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    """``select`` is settable live (ros2 param set): an integer was accepted (successful=True), stored as
    INTEGER and taken as "" (priority selection)."""
    import rclpy.node
    from rclpy.parameter import Parameter

    from controller_nodes.mux import MuxNode

    # MuxNode builds on rclpy's default context: give it this test's (own domain, shut down after).
    monkeypatch.setattr(rclpy.node, "get_default_context", lambda: context)
    node = MuxNode()
    try:
        (result,) = node.set_parameters([Parameter("select", Parameter.Type.INTEGER, 5)])
        assert not result.successful and "select must be a string" in result.reason, result
        assert "INTEGER 5" in result.reason
        assert node.get_parameter("select").value == "" and node.core.selected == ""
        (result,) = node.set_parameters([Parameter("select", Parameter.Type.STRING, "pd")])
        assert result.successful, result
        (result,) = node.set_parameters([Parameter("select", Parameter.Type.STRING, "nobody")])
        assert not result.successful and "nobody" in result.reason
    finally:
        node.destroy_node()


def test_mux_source_topics_may_be_absolute_its_output_may_not(context: Any) -> None:
    import rclpy
    from rclpy.parameter import Parameter

    from controller_nodes.mux import config_from_parameters

    def config(**overrides: Any) -> Any:
        node = rclpy.create_node("mux", namespace="/birotor", context=context,
                                 parameter_overrides=[Parameter(k.replace("__", "."), value=v)
                                                      for k, v in overrides.items()])
        try:
            return config_from_parameters(node)
        finally:
            node.destroy_node()

    cfg = config(sources=["teleop", "pd"], teleop__topic="/teleop/cmd")  # twist_mux style
    assert [s.topic for s in cfg.sources] == ["/teleop/cmd", "controllers/pd/cmd"] and cfg.output == "cmd"
    assert config(output="~/cmd").output == "~/cmd"  # relative: under the node's name
    with pytest.raises(ValueError, match="output must be a relative topic prefix such as 'cmd', got '/cmd'"):
        config(output="/cmd")
    with pytest.raises(ValueError, match=r"parameter teleop\.topic: '/teleop//cmd' is not a valid topic prefix"):
        config(sources=["teleop"], teleop__topic="/teleop//cmd")


# --- the start's box: one check, every path -----------------------------------------------------------------
def test_the_start_box_is_the_sim_configs_check_with_one_message() -> None:
    from sim_node.lockstep import SimNodeConfig, check_start_in_box
    from sim_node.params import VehicleParams

    with pytest.raises(ValueError) as from_sim:
        SimNodeConfig(start=(100.0, 0.0))
    with pytest.raises(ValueError) as from_fly:
        check_start_in_box((100.0, 0.0), (0.0, 0.0))  # what birotor fly and rollout call
    with pytest.raises(ValueError, match=r"the goal \(1e\+15, 0\) is farther than 1e\+06 m from the origin"):
        check_start_in_box((1e15 + 2, 0.0), (1e15, 0.0))
    check_start_in_box((1e6 - 2, 0.0), (1e6, 0.0))  # at the limit: fine
    assert str(from_sim.value) == str(from_fly.value)
    assert "the start (100, 0) is outside the box of +-5 m in x and in y around the goal (0, 0)" in str(from_sim.value)
    # around the goal, whatever the state vector's length; the box's edge is inside (Eq. 4.20: > 5 m ends)
    SimNodeConfig(start=(12.0, -3.0), goal=(8.0, 1.0))
    SimNodeConfig(start=(5.0, -5.0))
    with pytest.raises(ValueError, match="outside the box"):
        SimNodeConfig(vehicle=VehicleParams.with_tail(), start=(0.0, 5.5, 0, 0, 0, 0, 0, 0))
    # without stop_on_exit the run does not end at the box: such a start flies
    assert SimNodeConfig(start=(100.0, 0.0), stop_on_exit=False).start == (100.0, 0.0)


def test_the_sim_names_what_it_still_waits_for() -> None:
    """The start-up log (every 5 s) names each missing piece, the tail torque publisher included."""
    from sim_node.lockstep import SimNodeConfig
    from sim_node.node import SimNode
    from sim_node.params import VehicleParams

    def endpoint(topic: str, publishers: int = 0, subscribers: int = 0) -> Any:
        return types.SimpleNamespace(topic_name=topic, get_publisher_count=lambda: publishers,
                                     get_subscription_count=lambda: subscribers)

    cfg = SimNodeConfig(vehicle=VehicleParams.with_tail(), wait_for_subscribers=2, wait_for_recorder=True)
    sim = types.SimpleNamespace(
        cfg=cfg, pub_state=endpoint("/birotor/state", subscribers=2),
        sub_thrust=endpoint("/birotor/cmd/thrust", publishers=1), sub_tail=endpoint("/birotor/cmd/tail_torque"),
        pub_thrust=endpoint("/birotor/rotor_thrust", subscribers=1), pub_odom=endpoint("/birotor/odom"),
        pub_clock=endpoint("/clock", subscribers=1), pub_diag=endpoint("/diagnostics", subscribers=1))
    assert SimNode._graph_missing(sim) == [  # type: ignore[arg-type]
        "a tail torque command publisher on /birotor/cmd/tail_torque",
        "a subscriber of /birotor/odom (wait_for_recorder)"]
    sim.pub_state = endpoint("/birotor/state", subscribers=1)
    sim.sub_tail = None  # no tail: nothing to wait for there
    assert SimNode._graph_missing(sim)[0] == "1/2 state subscribers"  # type: ignore[arg-type]


# --- the launch files -------------------------------------------------------------------------------------------
@pytest.fixture
def graph() -> Iterator[Any]:
    """``birotor_bringup.graph`` from the source tree, under a name of its own (tests/test_colcon.py imports
    the installed one as ``birotor_bringup.graph``)."""
    name = "birotor_bringup_graph_under_test"
    spec = importlib.util.spec_from_file_location(name, BRINGUP / "birotor_bringup" / "graph.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # (dataclasses look their module up while the classes are made)
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(name, None)


def test_the_launch_graph_refuses_a_start_outside_the_box_and_an_existing_run(graph: Any, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"the start \(100, 0\) is outside the box"):
        graph.full_graph(graph.LaunchOptions.from_strings({"start": "[100.0, 0.0]"}))
    run = tmp_path / "run.mcap"
    run.write_bytes(b"a run")
    for build in (graph.full_graph, graph.sim_graph):
        with pytest.raises(ValueError, match="exists: the recorder never replaces a file"):
            build(graph.LaunchOptions.from_strings({"out": str(run)}))
        build(graph.LaunchOptions.from_strings({"out": str(run), "record": "false"}))  # not recorded: no matter
    # the controller alone has no start of its own: a goal far from the default start is no error
    (pd,) = graph.controller_graph(graph.LaunchOptions.from_strings({"goal": "[20.0, 0.0]"}))
    assert pd.parameters["goal"] == [20.0, 0.0]


class _Stub:
    """A launch action: its arguments, kept."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args, self.kwargs = args, kwargs


class _DeclareLaunchArgument(_Stub):
    @property
    def name(self) -> str:
        return str(self.args[0])


class _LaunchConfiguration(_Stub):
    def perform(self, context: Any) -> str:
        return str(context.launch_configurations[self.args[0]])


@pytest.fixture
def launch(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Any:
    """``launch`` and ``launch_ros`` are not on PyPI (tests/test_colcon.py parses the launch files instead):
    stand-ins for the few names graph.launch_description uses, so that it runs here."""
    import ament_index_python.packages

    modules = {
        "launch": {"LaunchDescription": lambda entities: list(entities)},
        "launch.actions": {"DeclareLaunchArgument": _DeclareLaunchArgument, "OpaqueFunction": _Stub,
                           "SetEnvironmentVariable": _Stub, "Shutdown": _Stub},
        "launch.substitutions": {"LaunchConfiguration": _LaunchConfiguration},
        "launch_ros": {},
        "launch_ros.actions": {"Node": _Stub},
    }
    for name, attrs in modules.items():
        module = types.ModuleType(name)
        module.__dict__.update(attrs)
        monkeypatch.setitem(sys.modules, name, module)
    monkeypatch.setattr(ament_index_python.packages, "get_package_share_directory",
                        lambda package: str(tmp_path / "share" / package))
    return types.SimpleNamespace(tmp=tmp_path)


def _launch(graph: Any, which: str, given: dict[str, str], command_line: list[str],
            launch_file: str = "/ws/install/birotor_bringup/share/birotor_bringup/launch/birotor.launch.py",
            parent: dict[str, str] | None = None) -> tuple[list[str], list[Any]]:
    """Run launch_description(which) as ``launch`` would: the declared arguments' defaults, the
    configurations given (``given``, and a parent's ``parent``), then the OpaqueFunction. Returns the
    declared argument names and the Nodes."""
    entities = graph.launch_description(which)
    declared = [e for e in entities if isinstance(e, _DeclareLaunchArgument)]
    (opaque,) = [e for e in entities if type(e) is _Stub and "function" in e.kwargs]
    configurations = {**(parent or {}), **given}
    for argument in declared:
        configurations.setdefault(argument.name, argument.kwargs["default_value"])
    context = types.SimpleNamespace(
        argv=[f"{k}:={v}" for k, v in given.items()] if parent is None else [f"{k}:={v}" for k, v in parent.items()],
        launch_configurations=configurations,
        get_locals_as_dict=lambda: {"current_launch_file_path": launch_file})
    old_argv = sys.argv
    sys.argv = command_line
    try:
        nodes = opaque.kwargs["function"](context)
    finally:
        sys.argv = old_argv
    return [a.name for a in declared], nodes


def test_a_misspelled_launch_argument_fails_naming_it(graph: Any, launch: Any) -> None:
    out = str(launch.tmp / "run.mcap")
    typo = {"contollers": "policy", "out": out}
    with pytest.raises(ValueError, match=r"unknown launch argument\(s\) \['contollers'\].*did you mean controllers"):
        _launch(graph, "full", typo, ["ros2", "launch", "birotor_bringup", "birotor.launch.py", "contollers:=policy"])
    path = "/ws/install/birotor_bringup/share/birotor_bringup/launch/birotor.launch.py"
    with pytest.raises(ValueError, match="contollers"):  # ros2 launch PATH
        _launch(graph, "full", typo, ["ros2", "launch", path, "contollers:=policy"], launch_file=path)
    # what ros2 launch's own options set (--launch-prefix) is no argument of the file's
    names, nodes = _launch(graph, "full", {"launch-prefix": "gdb -ex run", "duration": "0.3", "out": out},
                           ["ros2", "launch", "--launch-prefix", "gdb -ex run", "birotor_bringup", "birotor.launch.py",
                            "duration:=0.3"])
    assert [n.kwargs["name"] for n in nodes] == ["sim", "pd", "mux", "recorder"]
    assert nodes[0].kwargs["parameters"][1]["duration"] == 0.3
    assert names == [*graph.LaunchOptions.defaults_as_strings(), "params_file"]


def test_an_included_launch_is_not_refused_for_its_parents_arguments(graph: Any, launch: Any) -> None:
    """A parent launch file's own arguments (given on its command line) share the launch context with
    the file it includes, and launch keeps no record of who set a configuration: the file checks the
    command line only when it is the file the command line names."""
    given = {"duration": "0.3", "out": str(launch.tmp / "run.mcap")}  # what the parent passes it
    _, nodes = _launch(graph, "full", given, ["ros2", "launch", "my_robot", "everything.launch.py",
                                              "use_rviz:=true"], parent={"use_rviz": "true"})
    assert [n.kwargs["name"] for n in nodes] == ["sim", "pd", "mux", "recorder"]
    assert nodes[0].kwargs["parameters"][1]["duration"] == 0.3


def test_controller_launch_declares_only_what_the_controller_uses(graph: Any, launch: Any) -> None:
    line = ["ros2", "launch", "birotor_bringup", "controller.launch.py"]
    file = "/ws/share/birotor_bringup/launch/controller.launch.py"
    names, (node,) = _launch(graph, "controller", {"mode": "realtime"}, [*line, "mode:=realtime"], launch_file=file)
    assert names == [*graph.GRAPH_ARGUMENTS["controller"], "params_file"]
    assert not {"start", "duration", "record", "out", "seed", "robot_state_publisher"} & set(names)
    params = node.kwargs["parameters"][1]
    assert params["output"] == "cmd" and params["realtime_priority"] == 10  # mode: the controller's priority
    for unused in ("start", "duration", "record", "out", "seed", "robot_state_publisher"):
        with pytest.raises(ValueError, match=rf"unknown launch argument\(s\) \['{unused}'\]"):
            _launch(graph, "controller", {unused: "1"}, [*line, f"{unused}:=1"], launch_file=file)
    # and none of them changes what it starts
    base = graph.controller_graph(graph.LaunchOptions())
    for unused, value in (("start", "[100.0, 0.0]"), ("duration", "9"), ("record", "false"), ("out", "x.mcap"),
                          ("seed", "3"), ("robot_state_publisher", "true")):
        assert graph.controller_graph(graph.LaunchOptions.from_strings({unused: value})) == base, unused
    # the launch files compile, each asking for its graph (tests/test_colcon.py checks them installed)
    source = (BRINGUP / "launch" / "controller.launch.py").read_text()
    compile(source, "controller.launch.py", "exec")
    assert 'launch_description("controller")' in source


# --- config/birotor.yaml: every parameter of every node it configures -------------------------------------------
NODE_OF_SECTION = {"sim": "sim", "pd": "controller", "policy": "controller", "mux": "mux", "recorder": "recorder"}


def _declared(which: str) -> dict[str, Any]:
    """The parameters a node declares, with their defaults (its config_from_parameters, no ROS)."""
    from birotor.ros_util import DeclaredParameters

    module = importlib.import_module(MODULES[which])
    node = DeclaredParameters()
    try:
        module.config_from_parameters(node)
    except ValueError:  # a parameter without a usable default (the recorder's out): declared all the same
        pass
    return node.declared


def _flat(params: dict[str, Any], prefix: str = "") -> list[str]:
    out: list[str] = []
    for key, value in params.items():
        out += _flat(value, f"{prefix}{key}.") if isinstance(value, dict) else [prefix + key]
    return out


@pytest.mark.parametrize("config", sorted(p.name for p in (BRINGUP / "config").glob("*.yaml")))
def test_the_parameter_files_list_every_parameter_each_node_declares(config: str) -> None:
    """config/*.yaml is documented as holding every node's parameters: a parameter added to a node (as
    realtime_priority was, to four of them) must be added there too, and nothing there undeclared."""
    import re

    data = yaml.safe_load((BRINGUP / "config" / config).read_text())
    assert {key.split("/")[-1] for key in data} == set(NODE_OF_SECTION)
    for key, body in data.items():
        which = NODE_OF_SECTION[key.split("/")[-1]]
        given = _flat(body["ros__parameters"])
        declared = _declared(which)
        missing = [name for name in declared if name not in given]
        assert missing == [], f"{config}, {key}: missing {missing}"
        node_class = {"mux": "MuxNode"}.get(which)
        accepted = [re.compile(p) for p in getattr(getattr(importlib.import_module(MODULES[which]), node_class, None),
                                                   "ACCEPTED_UNDECLARED", ())] if node_class else []
        extra = [n for n in given if n not in declared and not any(p.fullmatch(n) for p in accepted)]
        assert extra == [], f"{config}, {key}: not declared by the {which} node: {extra}"


def test_the_controller_node_documents_every_parameter() -> None:
    import controller_nodes.node as module

    doc = module.__doc__ or ""
    undocumented = [name for name in _declared("controller") if f"``{name}``" not in doc]
    assert undocumented == [], undocumented


def test_the_mux_controller_and_recorder_nodes_do_not_load_the_physics() -> None:
    """They speak the graph's protocol (sim_node.protocol), not the world's: no pymunk in their processes."""
    proc = subprocess.run([sys.executable, "-c", "import sys, controller_nodes.node, controller_nodes.mux, "
                           "runlog.recorder_node; print(sorted(m for m in sys.modules if m.startswith(('pymunk', "
                           "'sim_node.world', 'sim_node.lockstep'))))"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]", proc.stdout
