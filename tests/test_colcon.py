"""``colcon build`` of the ament_python packages in ``ros_pkgs/``, and ``ros2 run``'s view of the result.

There is no ``ros2`` CLI here (the ROS 2 wheels ship no ros2cli), so the test does what ``ros2 run PKG EXE`` does:
source ``install/setup.sh``, find the package prefix through the ament index (``ament_index_python``, the library
``ros2 run`` uses), take ``<prefix>/lib/<pkg>/<exe>`` and execute it. One build (about 3 s) serves every test.
"""

from __future__ import annotations

import ast
import importlib
import os
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from catkin_pkg.package import parse_package

ROOT = Path(__file__).resolve().parents[1]
ROS_PKGS = ROOT / "ros_pkgs"
COLCON = Path(sys.prefix) / "bin" / "colcon"

# package -> executables, and the project module each executable wraps.
EXECUTABLES = {
    "birotor_sim": {"sim_node": "sim_node.node"},
    "birotor_control": {"controller_node": "controller_nodes.node", "cmd_mux": "controller_nodes.mux"},
    "birotor_recorder": {"recorder": "runlog.recorder_node"},
    "birotor_bringup": {},
}

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def install(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Build every package once into a temporary workspace (nothing is written into the repository)."""
    base = tmp_path_factory.mktemp("colcon")
    cmd = [str(COLCON), "--log-base", str(base / "log"), "build", "--base-paths", str(ROS_PKGS),
           "--build-base", str(base / "build"), "--install-base", str(base / "install"),
           "--event-handlers", "console_direct-", "console_start_end-"]
    proc = subprocess.run(cmd, cwd=base, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, f"colcon build failed:\n{proc.stdout}\n{proc.stderr}"
    return base / "install"


@pytest.fixture(scope="module")
def sourced_env(install: Path) -> dict[str, str]:
    """The environment after ``. install/setup.sh``, as a user gets it in a shell."""
    proc = subprocess.run(["bash", "-c", f'. "{install}/setup.sh" && env -0'], capture_output=True, timeout=60)
    assert proc.returncode == 0, proc.stderr.decode()
    env = dict(line.split("=", 1) for line in proc.stdout.decode().split("\0") if "=" in line)
    # The ROS message packages are wheels in the venv: ament lookups need its prefix too (conftest sets it).
    assert sys.prefix in env["AMENT_PREFIX_PATH"].split(os.pathsep)
    return env


@pytest.mark.parametrize("pkg", sorted(EXECUTABLES))
def test_package_xml_is_valid_ament_python(pkg: str) -> None:
    # An invalid manifest (e.g. an e-mail without a top-level domain) makes colcon build the package silently as a
    # plain Python package, without the ament index hooks: validate it the way colcon's ROS identification does.
    package = parse_package(ROS_PKGS / pkg / "package.xml")
    package.validate()
    assert package.name == pkg
    assert package.package_format == 3
    assert package.get_build_type() == "ament_python"


def _imported(code: str) -> set[str]:
    """Top-level modules loaded by ``code`` in a fresh interpreter."""
    code += "; import sys; print(' '.join(sorted({n.split('.')[0] for n in sys.modules})))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return set(proc.stdout.split())


@pytest.mark.parametrize("pkg", sorted(p for p, exes in EXECUTABLES.items() if exes))
def test_package_xml_declares_every_ros_package_its_nodes_import(pkg: str) -> None:
    """rosdep installs only what package.xml names: every ROS package (one in the ament index) a node
    imports, directly or through the project's modules, must be an exec_depend; what rclpy itself
    brings (its own dependencies) is rclpy's to declare. Measured by importing each node afresh."""
    from ament_index_python.packages import get_packages_with_prefixes

    ament = set(get_packages_with_prefixes())
    assert {"rclpy", "std_msgs"} <= ament
    declared = {d.name for d in parse_package(ROS_PKGS / pkg / "package.xml").exec_depends}
    rclpys_own = _imported("import rclpy, rclpy.node, rclpy.executors, rclpy.qos, rclpy.time") - {"rclpy"}
    for module in EXECUTABLES[pkg].values():
        needed = (_imported(f"import importlib; importlib.import_module({module!r})") - rclpys_own) & ament
        assert needed <= declared, f"{pkg}: {module} imports {sorted(needed - declared)}, not in package.xml"


@pytest.mark.parametrize("pkg", sorted(EXECUTABLES))
def test_installed_where_ros2_run_looks(pkg: str, install: Path, sourced_env: dict[str, str],
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    monkeypatch.setenv("AMENT_PREFIX_PATH", sourced_env["AMENT_PREFIX_PATH"])
    prefix = Path(get_package_prefix(pkg))
    assert prefix == install / pkg
    assert (prefix / "share/ament_index/resource_index/packages" / pkg).is_file()
    share = Path(get_package_share_directory(pkg))
    assert (share / "package.xml").read_text() == (ROS_PKGS / pkg / "package.xml").read_text()
    # colcon-ros writes this hook only for packages it built as ament_python.
    assert (share / "hook/ament_prefix_path.dsv").is_file()
    installed = sorted(p.name for p in (prefix / "lib" / pkg).iterdir()) if (prefix / "lib" / pkg).is_dir() else []
    assert installed == sorted(EXECUTABLES[pkg])
    for exe in installed:
        path = prefix / "lib" / pkg / exe
        assert os.access(path, os.X_OK), f"{path} is not executable"
        # The interpreter that built them: the one the birotor distribution is installed in.
        shebang = path.read_text().splitlines()[0]
        assert shebang.startswith("#!") and Path(shebang[2:]).resolve() == Path(sys.executable).resolve(), shebang


def test_missing_project_is_a_one_line_error(install: Path, sourced_env: dict[str, str]) -> None:
    """Without the ``birotor`` distribution importable, the executable says so instead of a traceback."""
    exe = install / "birotor_sim/lib/birotor_sim/sim_node"
    site = install / f"birotor_sim/lib/python{sys.version_info.major}.{sys.version_info.minor}/site-packages"
    # -S skips site-packages (and so the editable birotor install); PYTHONPATH still finds the ament package.
    proc = subprocess.run([sys.executable, "-S", str(exe)], capture_output=True, text=True, timeout=60,
                          env={**sourced_env, "PYTHONPATH": str(site)}, cwd=install)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    assert "cannot import sim_node.node" in proc.stderr and "birotor distribution" in proc.stderr


@pytest.fixture(scope="module")
def graph(install: Path) -> Iterator[Any]:
    """``birotor_bringup.graph`` as installed (the launch files' node descriptions), imported as they import it."""
    site = str(install / f"birotor_bringup/lib/python{sys.version_info.major}.{sys.version_info.minor}/site-packages")
    sys.path.insert(0, site)
    try:
        module = importlib.import_module("birotor_bringup.graph")
    finally:
        sys.path.remove(site)
    assert Path(module.__file__).is_relative_to(site)
    yield module
    for name in ("birotor_bringup.graph", "birotor_bringup"):
        sys.modules.pop(name, None)


def test_bringup_launch_and_config_files(install: Path, graph: Any) -> None:
    """Launch files compile and build a known graph; together they start every executable; configs are
    in the ros__parameters layout."""
    share = install / "birotor_bringup/share/birotor_bringup"
    sources = sorted(p.name for p in (ROS_PKGS / "birotor_bringup/launch").glob("*.launch.py"))
    assert sorted(p.name for p in (share / "launch").glob("*.launch.py")) == sources
    assert sources == ["birotor.launch.py", "controller.launch.py", "sim.launch.py"]
    started: set[tuple[str, str]] = set()
    opts = graph.LaunchOptions()
    for name in sources:
        path = share / "launch" / name
        tree = ast.parse(path.read_text(), filename=str(path))
        compile(tree, str(path), "exec")
        assert any(isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description" for n in tree.body)
        calls = [n for n in ast.walk(tree)
                 if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "launch_description"]
        assert len(calls) == 1 and isinstance(calls[0].args[0], ast.Constant), name
        which = calls[0].args[0].value
        assert which in graph.GRAPHS, f"{name} asks for an unknown graph {which!r}"
        specs = graph.GRAPHS[which](opts)
        started |= {(s.package, s.executable) for s in specs}
    assert started == {(pkg, exe) for pkg, exes in EXECUTABLES.items() for exe in exes}
    # every launch argument has a description
    assert set(graph.DESCRIPTIONS) == set(graph.LaunchOptions.defaults_as_strings())
    assert graph.LaunchOptions.from_strings(graph.LaunchOptions.defaults_as_strings()) == opts
    configs = sorted((share / "config").glob("*.yaml"))
    assert [p.name for p in configs] == ["birotor.yaml"]
    data = yaml.safe_load(configs[0].read_text())
    assert {node.split("/")[-1] for node in data} == {"sim", "pd", "policy", "mux", "recorder"}
    for node_name, body in data.items():
        assert set(body) == {"ros__parameters"}, f"{node_name} is not in the ros__parameters layout"
        assert body["ros__parameters"]["use_sim_time"] is True


@pytest.mark.parametrize("tail", [False, True])
def test_robot_state_publisher_gets_the_urdf_and_the_sims_joint_states(graph: Any, tail: bool) -> None:
    """robot_state_publisher:=true adds it (not installable here: its spec only) with the vehicle's URDF, on
    sim time, its joint_states remapped to the sim's state (JointState names = the URDF's joints)."""
    import xml.etree.ElementTree as ET

    opts = graph.LaunchOptions.from_strings({"robot_state_publisher": "true", "tail": str(tail).lower()})
    for build in (graph.full_graph, graph.sim_graph):
        (rsp,) = [s for s in build(opts) if s.package == "robot_state_publisher"]
        assert rsp.remappings == (("joint_states", "state"),) and rsp.namespace == "/birotor"
        assert rsp.parameters["use_sim_time"] is True
        (sim,) = [s for s in build(opts) if s.name == "sim"]  # the sim waits for it too (it reads state)
        readers = 1 + int(opts.record) + (len(opts.controllers) if build is graph.full_graph else 1)
        assert sim.parameters["wait_for_subscribers"] == readers
        robot = ET.fromstring(rsp.parameters["robot_description"])
        assert ("tail_link" in {link.get("name") for link in robot.findall("link")}) == tail
        assert "-r" in rsp.ros_args([]) and "joint_states:=state" in rsp.ros_args([])
    assert not [s for s in graph.full_graph(graph.LaunchOptions()) if s.package == "robot_state_publisher"]


@pytest.mark.parametrize(("mode", "nice"), [("lockstep", 10), ("realtime", 0)])
def test_the_launched_recorder_yields_the_cpu_as_fly_s_does(graph: Any, mode: str, nice: int) -> None:
    """The launch graph's recorder parameters come from birotor fly's own plan (FlyPlan.recorder_params):
    niceness 10 in lockstep (runlog.recorder_node, "Priority"); before, the launched one ran at 0."""
    (recorder,) = [s for s in graph.full_graph(graph.LaunchOptions.from_strings({"mode": mode}))
                   if s.name == "recorder"]
    assert recorder.parameters["nice"] == nice and recorder.parameters["use_sim_time"] is True
    assert set(recorder.parameters) == {"use_sim_time", "out", "tail", "metadata_json", "nice"}


@pytest.mark.parametrize(("values", "message"), [
    ({"tail": "maybe"}, "tail must be true or false"),
    ({"start": "[1.0, nan]"}, "start must be a non-empty list of finite numbers"),
    ({"start": "two"}, "start must be a list of numbers"),
    ({"duration": "-1"}, "duration must be >= 0"),
    ({"controllers": "pd,lqr"}, "unknown controller 'lqr'"),
    ({"controllers": "policy"}, "needs the launch argument policy_file"),
    ({"mode": "fast"}, "mode must be one of"),
    ({"namespace": "birotor"}, "namespace must be absolute"),
    ({"speed": "1"}, "unknown launch argument(s) ['speed']"),
])
def test_bad_launch_argument_is_named(graph: Any, values: dict[str, str], message: str) -> None:
    with pytest.raises(ValueError, match=re.escape(message)):
        graph.LaunchOptions.from_strings(values)


@pytest.mark.parametrize(("values", "message"), [
    ({"start": "[1.0, 2.0, 3.0]"}, "start must be 2 finite values"),
    ({"gains_file": "/nonexistent/gains.yaml"}, "gains_file /nonexistent/gains.yaml: no such file"),
    ({"controllers": "pd,policy"}, "controller.launch.py runs one controller"),
])
def test_bad_graph_fails_before_any_node_starts(graph: Any, values: dict[str, str], message: str) -> None:
    opts = graph.LaunchOptions.from_strings({"policy_file": "p", **values})
    build = graph.controller_graph if "controllers" in values else graph.full_graph
    with pytest.raises(ValueError, match=re.escape(message)):
        build(opts)


def test_launch_graph_flies_from_installed_executables(install: Path, sourced_env: dict[str, str], graph: Any,
                                                       tmp_path: Path) -> None:
    """What ``ros2 launch birotor_bringup birotor.launch.py duration:=0.3`` starts, run by hand from the
    installed executables (``launch`` is not on PyPI): sim, PD controller, mux and recorder fly 30 lockstep
    steps, the simulator ends the run, SIGINT stops the others cleanly, and the run file holds the run."""
    from birotor.graph import free_domain_id
    from runlog.reader import read_run

    out = tmp_path / "run.mcap"
    opts = graph.LaunchOptions.from_strings({"duration": "0.3", "start": "[1.0, 0.5]", "out": str(out)})
    specs = graph.full_graph(opts)
    assert [s.name for s in specs] == ["sim", "pd", "mux", "recorder"]
    # A domain nobody on this host uses (other engineers' graphs run at the same time), this host only.
    env = {**sourced_env, "ROS_DOMAIN_ID": str(free_domain_id()), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    defaults = str(install / "birotor_bringup/share/birotor_bringup/config/birotor.yaml")
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logs: dict[str, Path] = {}
    try:
        for spec in specs:
            params = tmp_path / f"{spec.name}.yaml"
            params.write_text(graph.ros_params_yaml(spec.parameters))
            exe = install / spec.package / "lib" / spec.package / spec.executable
            logs[spec.name] = tmp_path / f"{spec.name}.log"
            with open(logs[spec.name], "wb") as log:
                procs[spec.name] = subprocess.Popen([str(exe), *spec.ros_args([defaults, str(params)])], env=env,
                                                    cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=log,
                                                    stderr=subprocess.STDOUT)
        ender = next(s.name for s in specs if s.ends_launch)
        try:
            rc = procs[ender].wait(timeout=90)
        except subprocess.TimeoutExpired:
            pytest.fail("the simulator did not finish: " + "; ".join(
                f"{n}: {logs[n].read_text(errors='replace')[-400:]}" for n in procs))
        assert rc == 0, logs[ender].read_text()
        for proc in procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for name, proc in procs.items():
            assert proc.wait(timeout=30) == 0, f"{name}: {logs[name].read_text()}"
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    for name, path in logs.items():
        assert "Traceback" not in path.read_text(errors="replace"), f"{name}: {path.read_text()}"
    run = read_run(out)
    assert not run.problems, run.problems
    assert len(run.state) == 31  # the start state and 30 steps
    assert run.state.values[0, :2].tolist() == [1.0, 0.5]
    assert run.metadata["mode"] == "ros_graph" and run.controller == "pd"
    assert run.metadata["start"][:2] == [1.0, 0.5]


# node name in the launch files -> the module that declares its parameters
NODE_MODULES = {"sim": "sim_node/node.py", "pd": "controller_nodes/node.py", "policy": "controller_nodes/node.py",
                "mux": "controller_nodes/mux.py", "recorder": "runlog/recorder_node.py"}


def _declared(tree: ast.AST) -> list[str]:
    """Regexes of the names declared by ``param(node, NAME, default)`` calls (f-string parts match one token)."""
    out = []
    for call in ast.walk(tree):
        if isinstance(call, ast.Call) and getattr(call.func, "id", "") == "param" and len(call.args) >= 2:
            name = call.args[1]
            if isinstance(name, ast.Constant):
                out.append(re.escape(name.value))
            elif isinstance(name, ast.JoinedStr):
                out.append("".join(re.escape(v.value) if isinstance(v, ast.Constant) else "[^.]+" for v in name.values))
    return out


def declared_parameters(module: str) -> list[str]:
    tree = ast.parse((ROOT / module).read_text())
    names = ["use_sim_time", *_declared(tree)]
    if "vehicle_from_parameters(" in (ROOT / module).read_text():  # the sim's and the controller's
        util = ast.parse((ROOT / "birotor/ros_util.py").read_text())
        (fn,) = [n for n in util.body if isinstance(n, ast.FunctionDef) and n.name == "vehicle_from_parameters"]
        names += _declared(fn)
    return names


def _flat(params: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key, value in params.items():
        out += _flat(value, f"{prefix}{key}.") if isinstance(value, dict) else [prefix + key]
    return out


def _undeclared(node: str, names: list[str]) -> list[str]:
    patterns = declared_parameters(NODE_MODULES[node])
    return [n for n in names if not any(re.fullmatch(p, n) for p in patterns)]


def test_every_parameter_given_is_declared_by_its_node(install: Path, graph: Any) -> None:
    """rclpy silently ignores a parameter no node declares: a typo in birotor.yaml or the launch graph would be lost."""
    data = yaml.safe_load((install / "birotor_bringup/share/birotor_bringup/config/birotor.yaml").read_text())
    for key, body in data.items():
        node = key.split("/")[-1]
        assert _undeclared(node, _flat(body["ros__parameters"])) == [], f"birotor.yaml, {key}"
    cases = [{}, {"tail": "true", "mode": "realtime", "duration": "0"},
             {"controllers": "pd,policy", "policy_file": "a_shipped_name", "record": "false"}]
    for values in cases:
        opts = graph.LaunchOptions.from_strings(values)
        for which, build in graph.GRAPHS.items():
            if which == "controller" and len(opts.controllers) > 1:
                continue
            for spec in build(opts):
                assert _undeclared(spec.name, _flat(spec.parameters)) == [], f"{which} graph {values}: {spec.name}"
    # and the check itself sees a typo
    assert _undeclared("mux", ["sources", "pd.timeout", "pd.timeuot", "wait_for_source"]) == [
        "pd.timeuot", "wait_for_source"]
