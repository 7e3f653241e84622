"""The bi-rotor graph the launch files start, described without ``launch`` (so it is testable here).

A launch file only turns its arguments (strings) into :class:`LaunchOptions` and each
:class:`NodeSpec` of :func:`full_graph` / :func:`sim_graph` / :func:`controller_graph` into a
``launch_ros.actions.Node``. The same specs can be run by hand (``<prefix>/lib/<pkg>/<exe>
--ros-args -r __node:=NAME -r __ns:=NS --params-file ...``), which is what the test does, since
``launch`` is not on PyPI.

The graph is the one ``birotor fly`` starts (INTERFACES.md): the simulator, one controller node
per source, the command mux (twist_mux conventions: every controller publishes on
``controllers/<name>/cmd/*``, the mux forwards the selected one to ``cmd/*``), and the recorder.
The nodes' parameters come from ``birotor fly``'s own mapping (:func:`fly_plan`), so the two
cannot drift apart. Parameter defaults for every node are in ``config/birotor.yaml`` (for
``ros2 run`` too); the values here override them (later parameter files win, as in rcl).

Launch arguments: each launch file declares only the arguments its graph uses
(:data:`GRAPH_ARGUMENTS`); one given on the ``ros2 launch`` command line that the file does not
declare (``contollers:=policy``) fails the launch naming it (:func:`unknown_launch_arguments`),
where ``launch`` itself would set it as a configuration nobody reads.

PD gains: ``gains_file`` "" means the gains shipped with the project,
``controller_nodes/config/pd_gains_no_tail.yaml`` / ``pd_gains_tail.yaml`` (what
``birotor tune-pd`` writes), read by the controller node itself; they are referenced, not copied,
so a new tuning is picked up without rebuilding this package.
"""

from __future__ import annotations

import difflib
import json
import math
import os
import sys
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

NAMESPACE = "/birotor"
CONTROLLER_KINDS = ("pd", "policy")
MODES = ("lockstep", "realtime")


def _bool(text: str, name: str) -> bool:
    value = text.strip().lower()
    if value in ("true", "1", "yes", "on"):
        return True
    if value in ("false", "0", "no", "off"):
        return False
    raise ValueError(f"launch argument {name} must be true or false, got {text!r}")


def _float(text: str, name: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"launch argument {name} must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"launch argument {name} must be finite, got {text!r}")
    return value


def _floats(text: str, name: str) -> tuple[float, ...]:
    """``[2.0, 0.0]`` (YAML list, as ``-p start:=[2.0,0.0]``) or ``2.0 0.0`` / ``2.0,0.0``."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        value = None
    if not isinstance(value, list):
        value = text.replace(",", " ").split()
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"launch argument {name} must be a list of numbers such as [2.0, 0.0], got {text!r}") from None
    if not out or not all(math.isfinite(v) for v in out):
        raise ValueError(f"launch argument {name} must be a non-empty list of finite numbers, got {text!r}")
    return out


@dataclass(frozen=True)
class LaunchOptions:
    """The launch arguments, parsed and checked. Field names are the argument names.

    ``controllers``: the mux's sources in priority order, each ``pd`` or ``policy``; the first
    is selected at start (``/birotor/mux/select`` swaps live). ``duration`` in sim seconds,
    0 = until Ctrl-C; with a duration the launch ends when the simulator has finished.
    ``out``: the run file (relative to the launch's working directory).
    """

    namespace: str = NAMESPACE
    tail: bool = False
    controllers: tuple[str, ...] = ("pd",)
    gains_file: str = ""
    policy_file: str = ""
    start: tuple[float, ...] = (2.0, 0.0)
    goal: tuple[float, ...] = (0.0, 0.0)
    duration: float = 4.0
    mode: str = "lockstep"
    record: bool = True
    out: str = "birotor_run.mcap"
    seed: int = 0
    robot_state_publisher: bool = False

    def __post_init__(self) -> None:
        if not self.namespace.startswith("/") or (self.namespace.endswith("/") and self.namespace != "/"):
            raise ValueError(f"namespace must be absolute without a trailing '/' (/birotor), got {self.namespace!r}")
        if not self.controllers:
            raise ValueError("controllers must name at least one controller (pd, policy)")
        for kind in self.controllers:
            if kind not in CONTROLLER_KINDS:
                raise ValueError(f"controllers: unknown controller {kind!r}; choose from {CONTROLLER_KINDS}")
        if len(set(self.controllers)) != len(self.controllers):
            raise ValueError(f"controllers must not repeat a controller, got {list(self.controllers)}")
        if "policy" in self.controllers and not self.policy_file:
            raise ValueError("controller policy needs the launch argument policy_file (a .npz file or a shipped name)")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.duration < 0:
            raise ValueError(f"duration must be >= 0 s (0 = until Ctrl-C), got {self.duration}")
        if len(self.goal) != 2:
            raise ValueError(f"goal must be [g_x, g_y], got {list(self.goal)}")
        if self.record and not self.out:
            raise ValueError("record:=true needs the launch argument out (the run file)")

    @classmethod
    def from_strings(cls, values: dict[str, str]) -> LaunchOptions:
        """Parse launch arguments (all strings); an unknown or malformed one is a ValueError naming it."""
        known = {f.name for f in fields(cls)}
        check_known(values, known)
        parsed: dict[str, Any] = {}
        for name, text in values.items():
            if name in ("tail", "record", "robot_state_publisher"):
                parsed[name] = _bool(text, name)
            elif name in ("start", "goal"):
                parsed[name] = _floats(text, name)
            elif name == "duration":
                parsed[name] = _float(text, name)
            elif name == "seed":
                try:
                    parsed[name] = int(text)
                except ValueError:
                    raise ValueError(f"launch argument seed must be an integer, got {text!r}") from None
            elif name == "controllers":
                parsed[name] = tuple(c.strip() for c in text.replace(",", " ").split())
            else:
                parsed[name] = text.strip()
        return cls(**parsed)

    @classmethod
    def defaults_as_strings(cls) -> dict[str, str]:
        """Each argument's default as a launch argument string (for ``DeclareLaunchArgument``)."""
        out = {}
        for f in fields(cls):
            value = getattr(cls(), f.name)
            if isinstance(value, bool):
                out[f.name] = str(value).lower()
            elif isinstance(value, tuple) and f.name == "controllers":
                out[f.name] = ",".join(value)
            elif isinstance(value, tuple):
                out[f.name] = "[" + ", ".join(repr(v) for v in value) + "]"
            else:
                out[f.name] = str(value)
        return out


def check_known(given: Iterable[str], known: Iterable[str]) -> None:
    """ValueError naming the arguments of ``given`` not in ``known`` (with the nearest known name)."""
    names = set(known)
    refuse_unknown(sorted(set(given) - names), names)


def refuse_unknown(unknown: Sequence[str], known: Iterable[str]) -> None:
    """ValueError naming the ``unknown`` arguments (sorted; none: no error) with the nearest of ``known``."""
    known = sorted(known)
    if unknown:
        near = [f"{name} (did you mean {close[0]}?)" for name in unknown
                if (close := difflib.get_close_matches(name, known, n=1))]
        raise ValueError(f"unknown launch argument(s) {unknown}; known: {known}"
                         + (f"; {', '.join(near)}" if near else ""))


DESCRIPTIONS = {
    "namespace": "namespace of the graph (INTERFACES.md: every topic relative to it)",
    "tail": "true: the vehicle with the torque-actuated tail",
    "controllers": "mux sources in priority order, comma separated: pd, policy (the first is selected)",
    "gains_file": "PD gains YAML (ros__parameters layout); empty: the shipped gains of controller_nodes/config",
    "policy_file": "policy file (.npz) or the name of a shipped policy, for the policy controller",
    "start": "start [p_x, p_y] (m) or the full state vector",
    "goal": "goal point [g_x, g_y] (m)",
    "duration": "run length in sim seconds; 0: until Ctrl-C",
    "mode": "lockstep (deterministic, as fast as possible) or realtime (wall clock at 1/dt)",
    "record": "true: record the run into out (MCAP, rosbag2-compatible)",
    "out": "the run file the recorder writes",
    "seed": "seed stored in the run metadata (the graph itself is deterministic in lockstep)",
    "robot_state_publisher": "true: also robot_state_publisher on the vehicle's URDF (sim_node.urdf), remapped "
                             "joint_states:=state, for /tf (world -> base_link -> tail_link) in RViz or Foxglove",
}


# The launch arguments each launch file declares: those its graph reads (LaunchOptions' fields; the
# rest keep their defaults), so that one it would ignore is refused as unknown. The controller alone
# reads no start, duration, recording or seed (and no robot_state_publisher); mode sets its real-time
# priority as birotor fly does (FlyPlan.realtime_priority).
GRAPH_ARGUMENTS: dict[str, tuple[str, ...]] = {
    "full": tuple(f.name for f in fields(LaunchOptions)),
    "sim": tuple(f.name for f in fields(LaunchOptions)),
    "controller": ("namespace", "tail", "controllers", "gains_file", "policy_file", "goal", "mode"),
}
# Declared by every launch file beside its LaunchOptions (launch_description).
PARAMS_FILE_ARGUMENT = "params_file"
# Configurations `ros2 launch` sets from its own options (--launch-prefix, --launch-prefix-filter).
CLI_CONFIGURATIONS = ("launch-prefix", "launch-prefix-filter")
GRAPH_DESCRIPTIONS = {"controller": {
    "mode": "the simulator's mode: realtime gives the controller SCHED_FIFO priority 10, as birotor fly does "
            "(lockstep: normal scheduling)"}}


def named_on_command_line(launch_file: str, argv: Sequence[str]) -> bool:
    """Whether ``launch_file`` is the file a ``ros2 launch`` command line (``argv``, as sys.argv)
    names: ``ros2 launch PACKAGE FILE`` or ``ros2 launch PATH``, not a parent that includes it."""
    here = Path(launch_file)
    words = [a for a in argv[1:] if ":=" not in a and not a.startswith("-")]
    for i, word in enumerate(words):
        if Path(word).name != here.name:
            continue
        if os.sep in word:
            if Path(word).expanduser().resolve() == here.resolve():
                return True
        elif i > 0 and words[i - 1] in here.parts:
            return True
    return False


def unknown_launch_arguments(argv: Sequence[str], launch_file: str, declared: Iterable[str],
                             process_argv: Sequence[str] | None = None) -> list[str]:
    """The ``name:=value`` arguments of a ``ros2 launch`` command line (``argv``: the launch
    context's ``argv``, which ``ros2 launch`` sets to them) that ``declared`` lacks.

    ``launch`` sets every argument given as a launch configuration, declared or not, and keeps no
    record of who gave it: a configuration is also set by a parent launch file (its own arguments,
    what it passes an included file), and an included file's context ``argv`` is the parent's
    command line. So the names are checked only when this launch file is the one the command line
    names (``process_argv``, default sys.argv: :func:`named_on_command_line`); an included launch
    is not refused for its parent's arguments (nor checked: the parent's file is where a misspelled
    argument it passes is)."""
    if not named_on_command_line(launch_file, sys.argv if process_argv is None else process_argv):
        return []
    given = [arg.split(":=", 1)[0] for arg in argv if ":=" in arg]
    known = set(declared) | set(CLI_CONFIGURATIONS)
    return sorted({name for name in given if name not in known})


@dataclass(frozen=True)
class NodeSpec:
    """One node of the graph: what ``launch_ros.actions.Node`` gets."""

    package: str
    executable: str
    name: str
    namespace: str
    parameters: dict[str, Any] = field(default_factory=dict)
    ends_launch: bool = False  # its exit ends the launch (the simulator of a finite run)
    remappings: tuple[tuple[str, str], ...] = ()

    def ros_args(self, params_files: list[str]) -> list[str]:
        """The ``--ros-args`` tail that runs this node by hand, with its parameters in ``params_files``."""
        argv = ["--ros-args", "-r", f"__node:={self.name}", "-r", f"__ns:={self.namespace}"]
        for old, new in self.remappings:
            argv += ["-r", f"{old}:={new}"]
        for path in params_files:
            argv += ["--params-file", path]
        return argv


def ros_params_yaml(params: dict[str, Any]) -> str:
    """A parameters file applying ``params`` to whichever node loads it (as launch_ros writes them)."""
    return yaml.safe_dump({"/**": {"ros__parameters": params}}, sort_keys=False)


def _file(path: str, what: str) -> str:
    if not path:
        return ""
    resolved = Path(path).expanduser().resolve()
    if not resolved.is_file():
        raise ValueError(f"{what} {path}: no such file")
    return str(resolved)


def fly_plan(opts: LaunchOptions, record: bool | None = None, sim: bool = True) -> Any:
    """The flight as ``birotor fly`` plans it (:class:`birotor.commands.fly.FlyPlan`).

    Its ``sim_params`` / ``mux_params`` / ``ControllerSpec.params`` are the one mapping of a flight
    onto the nodes' parameters: a launched graph is the graph ``birotor fly`` starts. ``sim``
    false: a graph without the simulator (controller.launch.py), whose start is not its to check.
    """
    from birotor.commands.fly import ControllerSpec, FlyPlan
    from sim_node.lockstep import SimNodeConfig
    from sim_node.params import VehicleParams

    vehicle = VehicleParams.for_tail(opts.tail)
    goal = (opts.goal[0], opts.goal[1])
    if sim:
        # Checks start (in the box around the goal)/goal/duration/mode for this vehicle before any process starts.
        start = SimNodeConfig(vehicle=vehicle, start=opts.start, goal=goal, mode=opts.mode,
                              duration=opts.duration).start_state
    else:
        # Goal and mode only: no simulator flies from a start here (the plan's, the default, is unused).
        start = SimNodeConfig(vehicle=vehicle, goal=goal, mode=opts.mode, stop_on_exit=False).start_state
    policy = opts.policy_file
    if policy and Path(policy).expanduser().exists():
        policy = str(Path(policy).expanduser().resolve())  # else the name of a shipped policy
    controllers = tuple(
        ControllerSpec(kind, kind, gains_file=_file(opts.gains_file, "gains_file") if kind == "pd" else "",
                       policy_file=policy if kind == "policy" else "")
        for kind in opts.controllers
    )
    out = Path(opts.out).expanduser().resolve()
    if opts.record if record is None else record:
        from runlog.writer import existing_run

        if out.is_dir():
            raise ValueError(f"out {opts.out} is a directory")
        # The recorder refuses it too (runlog.recorder_node): here, before any node starts.
        if existing_run(out):
            raise ValueError(f"out {opts.out} exists: the recorder never replaces a file (as ros2 bag record "
                             "refuses an existing output); remove it or choose another out:=")
    return FlyPlan(vehicle=vehicle, start=tuple(float(v) for v in start), controllers=controllers, out=out,
                   goal=goal, duration=opts.duration, mode=opts.mode, seed=opts.seed)


def run_metadata(opts: LaunchOptions) -> dict[str, Any]:
    """The run description the recorder stores, as ``birotor fly`` writes it (controller: the selected one)."""
    from birotor.commands.fly import describe_controller
    from runlog.metadata import run_metadata as standard_metadata

    plan = fly_plan(opts)
    first = plan.controllers[0]
    extra = {
        "sim_mode": plan.mode,
        "graph": {"controllers": [asdict(c) for c in plan.controllers], "mux_select": first.name,
                  "launched_by": "birotor_bringup"},
    }
    return standard_metadata(plan.vehicle, describe_controller(first, plan.vehicle, plan.config), plan.start,
                             plan.goal, seed=opts.seed, mode="ros_graph", config=plan.config,
                             duration=opts.duration or None, namespace=opts.namespace, extra=extra)


def _sim(opts: LaunchOptions, plan: Any, controllers: int) -> NodeSpec:
    params = plan.sim_params()
    params.update({  # (use_sim_time: sim_params sets it, as for every node)
        # Lockstep starts when every state subscriber (controllers, recorder, robot_state_publisher) is
        # matched: no step is flown unanswered or unrecorded.
        "wait_for_subscribers": controllers + int(opts.record) + int(opts.robot_state_publisher),
        "wait_for_recorder": opts.record,
        "exit_when_done": opts.duration > 0,
    })
    return NodeSpec("birotor_sim", "sim_node", "sim", opts.namespace, params, ends_launch=opts.duration > 0)


def _recorder(opts: LaunchOptions, plan: Any) -> NodeSpec:
    params = plan.recorder_params(plan.out, {"metadata_json": json.dumps(run_metadata(opts))})
    return NodeSpec("birotor_recorder", "recorder", "recorder", opts.namespace, params)


def full_graph(opts: LaunchOptions) -> list[NodeSpec]:
    """Simulator, one controller per source, command mux and (``record``) recorder: ``birotor.launch.py``."""
    plan = fly_plan(opts)
    ns = opts.namespace
    specs = [_sim(opts, plan, len(plan.controllers))]
    specs += [NodeSpec("birotor_control", "controller_node", c.name, ns, plan.controller_params(c))
              for c in plan.controllers]
    specs.append(NodeSpec("birotor_control", "cmd_mux", "mux", ns, plan.mux_params(recorded=opts.record)))
    if opts.record:
        specs.append(_recorder(opts, plan))
    return specs + _tf(opts, plan)


def sim_graph(opts: LaunchOptions) -> list[NodeSpec]:
    """Simulator and (``record``) recorder only, for a controller started elsewhere: ``sim.launch.py``.

    The simulator waits for one controller publishing on ``cmd/*`` (``controller.launch.py``, e.g.
    on another machine of the same ROS_DOMAIN_ID); the run metadata names the controller of
    ``controllers`` (the one that machine runs).
    """
    plan = fly_plan(opts)
    specs = [_sim(opts, plan, 1)]
    if opts.record:
        specs.append(_recorder(opts, plan))
    return specs + _tf(opts, plan)


def _tf(opts: LaunchOptions, plan: Any) -> list[NodeSpec]:
    """robot_state_publisher on the sim's JointState (its names are the URDF's joints): /tf."""
    if not opts.robot_state_publisher:
        return []
    from sim_node.urdf import urdf

    return [NodeSpec("robot_state_publisher", "robot_state_publisher", "robot_state_publisher", opts.namespace,
                     {"use_sim_time": True, "robot_description": urdf(plan.vehicle)},
                     remappings=(("joint_states", "state"),))]


def controller_graph(opts: LaunchOptions) -> list[NodeSpec]:
    """One controller publishing straight on ``cmd/*`` (no mux): ``controller.launch.py``."""
    if len(opts.controllers) != 1:
        raise ValueError(f"controller.launch.py runs one controller, got controllers={','.join(opts.controllers)}")
    plan = fly_plan(opts, record=False, sim=False)
    (c,) = plan.controllers
    params = plan.controller_params(c)
    params["output"] = "cmd"
    return [NodeSpec("birotor_control", "controller_node", c.name, opts.namespace, params)]


GRAPHS = {"full": full_graph, "sim": sim_graph, "controller": controller_graph}


def launch_description(graph: str) -> Any:
    """The ``LaunchDescription`` of a launch file: its arguments, the Fast DDS environment of
    ``birotor fly`` (``birotor.graph.dds_env``), then one ``Node`` per :class:`NodeSpec`.

    ``launch``/``launch_ros`` are imported here, not at module level, so that the graph above is
    importable (and tested) where they are not installed.
    """
    from ament_index_python.packages import get_package_share_directory
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction, SetEnvironmentVariable, Shutdown
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    from birotor.graph import dds_env

    build = GRAPHS[graph]
    names = GRAPH_ARGUMENTS[graph]
    declared = (*names, PARAMS_FILE_ARGUMENT)
    defaults = LaunchOptions.defaults_as_strings()
    descriptions = {**DESCRIPTIONS, **GRAPH_DESCRIPTIONS.get(graph, {})}
    arguments = [DeclareLaunchArgument(name, default_value=defaults[name], description=descriptions[name])
                 for name in names]
    default_params = os.path.join(get_package_share_directory("birotor_bringup"), "config", "birotor.yaml")
    arguments.append(DeclareLaunchArgument(
        PARAMS_FILE_ARGUMENT, default_value=default_params,
        description="parameter defaults of every node (ros__parameters layout); the arguments above override them"))

    def nodes(context: Any) -> list[Any]:
        # An argument this file does not declare would be set and then ignored (launch refuses none).
        launch_file = str(context.get_locals_as_dict().get("current_launch_file_path", ""))
        refuse_unknown(unknown_launch_arguments(context.argv, launch_file, declared), declared)
        opts = LaunchOptions.from_strings({name: LaunchConfiguration(name).perform(context) for name in names})
        params_file = LaunchConfiguration(PARAMS_FILE_ARGUMENT).perform(context)
        return [
            Node(package=spec.package, executable=spec.executable, name=spec.name, namespace=spec.namespace,
                 parameters=[params_file, spec.parameters], remappings=list(spec.remappings), output="screen",
                 on_exit=[Shutdown(reason=f"{spec.name} finished the run")] if spec.ends_launch else None)
            for spec in build(opts)
        ]

    # The Fast DDS settings birotor fly runs with, unless the caller's environment chooses its own.
    environment = [SetEnvironmentVariable(k, v) for k, v in dds_env(os.environ).items()]
    return LaunchDescription([*arguments, *environment, OpaqueFunction(function=nodes)])
