"""``birotor fly``: the ROS 2 graph: sim node, controller node(s), command mux and recorder, each
its own process, on an isolated DDS domain; then the run is evaluated like ``birotor eval``.

Sequence: pick a free random ROS_DOMAIN_ID (or ``--domain-id``), discovery limited to this host
(``--network``: the subnet); start the controllers (each on ``controllers/<name>/cmd``), the
mux, the recorder and the simulator. They wait for one another by matching (the mux opens its
outputs when it hears every controller, the recorder subscribes ``state`` when it hears every
other topic, the sim steps when it has all its state subscribers and a command publisher),
so the first step is never lost. The sim exits at the end of the run (``--duration`` or on
leaving the 10 m box, as ``birotor rollout`` does); the recorder is then stopped (SIGINT:
it drains and closes the file), then the others (SIGINT, SIGTERM, SIGKILL after timeouts;
nothing is left behind on an error or Ctrl-C either).

``--swap-at T --swap-to KIND`` starts a second controller (``pd`` with ``--swap-gains YAML``, or
``policy`` with ``--swap-policy FILE``) and the mux switches to it with the answer to the first
state at or after T (deterministic in lockstep). ``--mode realtime`` flies in wall-clock time.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from controller_nodes.base import build_controller
from sim_node.lockstep import MAX_DURATION_S, SimCounters, check_start_in_box
from sim_node.params import SimConfig, VehicleParams

from .checks import check_duration, check_positions, check_seed, say_filled_gains
from .rollout import policy_inputs, start_state

# --lockstep-timeout's bound: a minute per step is already a flight that mostly waits; more is a typo.
MAX_LOCKSTEP_TIMEOUT_S = 60.0
STARTUP_TIMEOUT = 90.0  # s of wall time for the processes to start and match (a loaded 2-core machine)


@dataclass(frozen=True)
class ControllerSpec:
    name: str  # the mux source name
    kind: str  # pd | policy
    gains_file: str = ""
    policy_file: str = ""

    def params(self, vehicle: VehicleParams, goal: tuple[float, float], config: SimConfig) -> dict[str, Any]:
        return {
            "use_sim_time": True, "controller": self.kind, "gains_file": self.gains_file,
            "policy_file": self.policy_file, "tail": vehicle.tail, "vehicle_json": json.dumps(vehicle.to_dict()),
            "goal": [float(goal[0]), float(goal[1])], "output": f"controllers/{self.name}/cmd", "dt": config.dt,
        }


@dataclass(frozen=True)
class FlyPlan:
    """Everything one flight needs (built from the command line by :func:`plan_from_args`)."""

    vehicle: VehicleParams
    start: tuple[float, ...]
    controllers: tuple[ControllerSpec, ...]
    out: Path
    goal: tuple[float, float] = (0.0, 0.0)
    duration: float = 4.0
    mode: str = "lockstep"
    swap_at: float = -1.0
    swap_to: str = ""
    domain_id: int | None = None
    network: bool = False
    seed: int | None = None
    config: SimConfig = field(default_factory=SimConfig)
    lockstep_timeout: float = 1.0
    command_timeout: float = 0.1

    @property
    def source_timeout(self) -> float:
        # lockstep: generous (a busy machine must not fake a dead controller), half the sim's wait for an
        # answer (0.5 s by default), so that the mux falls back before the sim counts a late step, and a
        # controller given a longer --lockstep-timeout is not judged dead sooner; realtime: 5 steps.
        return 0.5 * self.lockstep_timeout if self.mode == "lockstep" else 5 * self.config.dt

    def sim_params(self) -> dict[str, Any]:
        return {
            "use_sim_time": True,  # its own clock is its step (birotor.ros_util.SimClock)
            "tail": self.vehicle.tail, "vehicle_json": json.dumps(self.vehicle.to_dict()),
            "dt": self.config.dt, "substeps": self.config.substeps, "iterations": self.config.iterations,
            "start": [float(v) for v in self.start], "goal": [float(v) for v in self.goal], "mode": self.mode,
            "duration": float(self.duration), "lockstep_timeout": self.lockstep_timeout,
            "command_timeout": self.command_timeout, "wait_for_subscribers": len(self.controllers) + 1,
            "wait_for_recorder": True, "settle_time": 0.5, "exit_when_done": True, "stop_on_exit": True,
            "realtime_priority": self.realtime_priority,
        }

    @property
    def realtime_priority(self) -> int:
        # realtime: SCHED_FIFO for every thread of the sim, the controllers and the mux when
        # permitted (a warning otherwise; birotor.ros_util.realtime_scheduling). Not in lockstep:
        # there the loop runs flat out, and real-time priority would take the machine from
        # everything else (the recorder yields instead, runlog.recorder_node).
        return 10 if self.mode == "realtime" else 0

    def controller_params(self, spec: ControllerSpec) -> dict[str, Any]:
        return {**spec.params(self.vehicle, self.goal, self.config), "realtime_priority": self.realtime_priority}

    def recorder_params(self, out: Path, metadata: dict[str, str]) -> dict[str, Any]:
        """``metadata``: ``{"metadata_file": PATH}`` or ``{"metadata_json": TEXT}`` (the run description)."""
        return {
            "use_sim_time": True, "out": str(out), "tail": self.vehicle.tail, **metadata,
            # lockstep: the recorder yields the CPU to the loop (runlog.recorder_node, "Priority")
            "nice": 10 if self.mode == "lockstep" else 0,
        }

    def mux_params(self, recorded: bool = True) -> dict[str, Any]:
        # use_sim_time as every node (INTERFACES.md); no /clock subscription (birotor.ros_util.SimClock).
        # wait_for_subscribers: the mux forwards once its outputs have matched the sim's command reader
        # and (recorded) the recorder's, so that neither misses the answer to state 0.
        params: dict[str, Any] = {
            "use_sim_time": True, "sources": [c.name for c in self.controllers], "tail": self.vehicle.tail,
            "select": self.controllers[0].name, "swap_at": float(self.swap_at), "swap_to": self.swap_to,
            "realtime_priority": self.realtime_priority, "wait_for_subscribers": 1 + int(recorded),
            "wait_for_recorder": recorded,  # and its first reports (the first switch) reach the recorder too
        }
        for i, c in enumerate(self.controllers):
            params[f"{c.name}.topic"] = f"controllers/{c.name}/cmd"
            params[f"{c.name}.priority"] = len(self.controllers) - i
            params[f"{c.name}.timeout"] = self.source_timeout
        return params


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--controller", choices=("pd", "policy"), default="pd", help="the controller that takes off")
    parser.add_argument("--tail", action="store_true", help="the vehicle with the torque-actuated tail")
    parser.add_argument("--start", nargs=2, type=float, metavar=("PX", "PY"),
                        help="start position, m (default 2 0, or with --seed a random start, as birotor rollout)")
    parser.add_argument("--goal", nargs=2, type=float, metavar=("GX", "GY"), default=(0.0, 0.0),
                        help="goal position, m (default 0 0)")
    parser.add_argument("--duration", type=float, default=4.0, help="seconds of sim time (default %(default)s)")
    parser.add_argument("--out", type=Path, metavar="RUN.mcap",
                        help="run file (default runs/fly_<controller>_<vehicle>.mcap)")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                        help="lockstep: deterministic, as fast as the loop goes; realtime: wall clock")
    parser.add_argument("--gains", type=Path, metavar="YAML", help="PD gains of the first controller")
    parser.add_argument("--policy", metavar="FILE", help="policy file (or shipped name) of the first controller")
    parser.add_argument("--swap-at", type=float, metavar="T", help="swap controllers at sim time T, s")
    parser.add_argument("--swap-to", choices=("pd", "policy"), help="the controller swapped to")
    parser.add_argument("--swap-gains", type=Path, metavar="YAML", help="PD gains of the controller swapped to")
    parser.add_argument("--swap-policy", metavar="FILE", help="policy of the controller swapped to")
    parser.add_argument("--lockstep-timeout", type=float, metavar="S",
                        help="lockstep: wall seconds the sim waits for each step's answer before it holds the last "
                             "command and counts a late step (default 1; raise it for a slow controller or "
                             "a busy machine; the mux's source timeout is half of it)")
    parser.add_argument("--domain-id", type=int, metavar="N", help="ROS_DOMAIN_ID (default: a free random one)")
    parser.add_argument("--network", action="store_true",
                        help="open discovery to the subnet (default: this host only)")
    parser.add_argument("--seed", type=int,
                        help="recorded in the run; without --start it draws the start around --goal (as rollout)")
    parser.add_argument("--json", action="store_true", help="print the evaluation as one JSON object")
    parser.add_argument("--logs", type=Path, metavar="DIR", help="keep the nodes' parameter files and logs here")


def _check_file(path: Path | None, what: str) -> str:
    if path is None:
        return ""
    if not Path(path).is_file():
        raise ValueError(f"{what} {path}: no such file")
    return str(Path(path).resolve())


def _policy_path(value: str | None) -> str:
    if value is None:
        return ""
    path = Path(value)
    return str(path.resolve()) if path.exists() else value  # else a shipped policy's name


def plan_from_args(args: argparse.Namespace) -> FlyPlan:
    """Validate the command line into a :class:`FlyPlan` (ValueError names what is wrong)."""
    from runlog.writer import refuse_inputs

    check_duration(args.duration, SimConfig().dt, MAX_DURATION_S, streams=True)
    check_positions(args.start, args.goal)
    check_seed(args.seed)
    vehicle = VehicleParams.for_tail(args.tail)
    start = start_state(args, vehicle)  # as birotor rollout's: the same options fly the same run
    check_start_in_box((float(start[0]), float(start[1])), args.goal)
    if args.controller == "policy" and not args.policy:
        raise ValueError("--controller policy needs --policy FILE")
    if args.controller == "pd" and args.policy:
        raise ValueError("--policy applies to --controller policy")
    if args.controller == "policy" and args.gains:
        raise ValueError("--gains applies to --controller pd")
    if (args.swap_at is None) != (args.swap_to is None):
        raise ValueError("--swap-at and --swap-to go together")
    if args.swap_at is not None and not (math.isfinite(args.swap_at) and 0 <= args.swap_at < args.duration):
        raise ValueError(f"--swap-at must be within the flight [0, {args.duration}) s, got {args.swap_at}")
    if args.swap_to is None and (args.swap_gains or args.swap_policy):
        raise ValueError("--swap-gains / --swap-policy need --swap-at and --swap-to")
    if args.swap_to == "policy" and not args.swap_policy:
        raise ValueError("--swap-to policy needs --swap-policy FILE")
    if args.swap_to == "pd" and args.swap_policy:
        raise ValueError("--swap-policy applies to --swap-to policy")
    if args.swap_to == "policy" and args.swap_gains:
        raise ValueError("--swap-gains applies to --swap-to pd")
    lockstep_timeout = FlyPlan.lockstep_timeout if args.lockstep_timeout is None else args.lockstep_timeout
    if args.lockstep_timeout is not None and args.mode != "lockstep":
        raise ValueError("--lockstep-timeout applies to --mode lockstep")
    if not (math.isfinite(lockstep_timeout) and 0 < lockstep_timeout <= MAX_LOCKSTEP_TIMEOUT_S):
        raise ValueError(f"--lockstep-timeout must be a number of seconds in (0, {MAX_LOCKSTEP_TIMEOUT_S:g}], "
                         f"got {lockstep_timeout}")
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        raise ValueError(f"--domain-id must be in 0..232, got {args.domain_id}")
    first = ControllerSpec(args.controller, args.controller, _check_file(args.gains, "--gains"),
                           _policy_path(args.policy))
    controllers = [first]
    swap_to = ""
    if args.swap_to is not None:
        name = args.swap_to if args.swap_to != first.name else f"{args.swap_to}_2"
        controllers.append(ControllerSpec(name, args.swap_to, _check_file(args.swap_gains, "--swap-gains"),
                                          _policy_path(args.swap_policy)))
        swap_to = name
    # A directory --out, or one whose directory cannot be made, fly() refuses first (prepare_output).
    out = args.out or Path("runs") / f"fly_{args.controller}_{'tail' if args.tail else 'no_tail'}.mcap"
    # An --out naming an input would replace it with the recording (renamed onto --out at the end).
    inputs = policy_inputs("--policy", args.policy) + policy_inputs("--swap-policy", args.swap_policy)
    inputs += [(name, path) for name, path in (("--gains", args.gains), ("--swap-gains", args.swap_gains))
               if path is not None]
    refuse_inputs(out, inputs)
    return FlyPlan(
        vehicle=vehicle, start=tuple(float(v) for v in start), controllers=tuple(controllers), out=out,
        goal=(float(args.goal[0]), float(args.goal[1])), duration=float(args.duration), mode=args.mode,
        swap_at=-1.0 if args.swap_at is None else float(args.swap_at), swap_to=swap_to,
        domain_id=args.domain_id, network=args.network, seed=args.seed,
        lockstep_timeout=float(lockstep_timeout),
    )


def describe_controller(spec: ControllerSpec, vehicle: VehicleParams, config: SimConfig) -> dict[str, Any]:
    """Build the control law here too: a bad gains/policy file fails before any process starts,
    and its description (gains, or policy file and hash) goes into the run metadata. A partial gains
    file is said to have been completed from the shipped gains."""
    desc = build_controller(spec.kind, vehicle, config, spec.gains_file, spec.policy_file).describe()
    if spec.kind == "pd":
        say_filled_gains("fly", spec.gains_file, vehicle.tail)
    return desc


@dataclass
class FlyResult:
    out: Path
    domain_id: int
    wall_time: float
    exit_codes: dict[str, int]
    rss_mb: dict[str, float]  # peak sampled resident memory per node
    pids: dict[str, int]


def fly(plan: FlyPlan, workdir: Path, monitor: Callable[[Any], None] | None = None) -> FlyResult:
    """Run one flight (see the module doc); ``monitor(graph)`` is called every 0.1 s while it flies."""
    from runlog.metadata import run_metadata
    from runlog.writer import prepare_output

    descriptions = [describe_controller(c, plan.vehicle, plan.config) for c in plan.controllers]
    # Before any process starts: not a directory, its directory made (or a one-line error), as rollout's, after
    # the controllers loaded (a refused one leaves no new directory behind).
    prepare_output(plan.out)
    extra: dict[str, Any] = {
        "sim_mode": plan.mode,
        "graph": {"controllers": [asdict(c) for c in plan.controllers], "mux_select": plan.controllers[0].name},
    }
    if plan.swap_to:
        extra["swap"] = {"at": plan.swap_at, "to": plan.swap_to, "controller": descriptions[1]}
    metadata = run_metadata(
        plan.vehicle, descriptions[0], plan.start, plan.goal, seed=plan.seed, mode="ros_graph", config=plan.config,
        duration=plan.duration, extra=extra,
    )
    out = plan.out.resolve()
    # Recorded next to the target and renamed once complete: a failed flight never eats an old
    # run; its partial recording stays as RUN.mcap.part (``birotor recover`` reads it).
    part = out.with_name(out.name + ".part")
    claim_recording(part)
    try:
        return _fly(plan, workdir, monitor, descriptions, metadata, out, part)
    finally:
        # A flight that failed before its recorder wrote a byte leaves no empty .part behind
        # (one with data stays, for `birotor recover`).
        if part.exists() and part.stat().st_size == 0:
            part.unlink(missing_ok=True)


def _part_hint(part: Path) -> str:
    """What a failed flight left of its recording, and how to read it."""
    try:
        size = part.stat().st_size
    except OSError:
        return ""
    if size == 0:
        return "\nnothing was recorded"
    return (f"\nthe recording so far is in {part} ({size:,} bytes): `birotor recover {part}` makes it a readable "
            "run file")


def claim_recording(part: Path) -> None:
    """Create the recording's ``RUN.mcap.part`` exclusively (the recorder then writes into it): a
    second flight into the same ``--out`` while one flies, or one that would truncate the
    ``.part`` a cut-short flight left (what ``birotor recover`` reads), is refused."""
    from runlog.writer import create_exclusive

    try:
        created = create_exclusive(part, 0o644)
    except OSError as exc:
        raise ValueError(f"cannot create the recording {part}: {exc.strerror or exc}") from None
    if not created:
        raise ValueError(
            f"{part} exists: another flight is recording into it, or one was cut short (`birotor recover "
            f"{part}` reads what it holds); remove it or choose another --out")


def _fly(plan: FlyPlan, workdir: Path, monitor: Callable[[Any], None] | None, descriptions: list[dict[str, Any]],
         metadata: dict[str, Any], out: Path, part: Path) -> FlyResult:
    from birotor.graph import Graph, NodeFailed, exit_description, free_domain_id, graph_env, rss_mb

    domain = plan.domain_id if plan.domain_id is not None else free_domain_id()
    meta_file = workdir / "run_metadata.json"
    workdir.mkdir(parents=True, exist_ok=True)
    meta_file.write_text(json.dumps(metadata))
    peak: dict[str, float] = {}
    started = time.monotonic()
    graph = Graph(graph_env(domain, plan.network), workdir)
    try:
        with graph:
            for spec, desc in zip(plan.controllers, descriptions, strict=True):
                if spec.kind == "pd":
                    # The gains read once, here: the node flies exactly what the metadata records.
                    from controller_nodes.pd import PDGains

                    gains_file = workdir / f"{spec.name}_gains.yaml"
                    source = spec.gains_file or "the shipped gains"
                    PDGains.from_dict(desc["gains"]).to_yaml(gains_file, provenance=f"birotor fly: {source}",
                                                              tail=plan.vehicle.tail)
                    spec = replace(spec, gains_file=str(gains_file))
                graph.start_node("controller", spec.name, plan.controller_params(spec))
            graph.start_node("mux", "mux", plan.mux_params())
            graph.start_node("recorder", "recorder", plan.recorder_params(part, {"metadata_file": str(meta_file)}))
            graph.start_node("sim", "sim", plan.sim_params())
            others = [n for n in graph.procs if n != "sim"]
            # Sim time runs at least 10x slower than the loop can in lockstep on a loaded machine;
            # realtime takes the duration. Either way the startup budget comes on top.
            budget = STARTUP_TIMEOUT + plan.duration * (10.0 * max(1.0, plan.lockstep_timeout)
                                                        if plan.mode == "lockstep" else 1.5)
            deadline = time.monotonic() + budget
            rc = None
            while rc is None and time.monotonic() < deadline:
                try:
                    rc = graph.wait("sim", 0.1, watch=others)
                except NodeFailed as exc:
                    raise ValueError(f"the flight failed: {exc}{_part_hint(part)}") from None
                for name, proc in graph.procs.items():
                    value = rss_mb(proc.pid)
                    if value == value:
                        peak[name] = max(peak.get(name, 0.0), value)
                if monitor is not None:
                    monitor(graph)
            if rc is None:
                raise ValueError(f"the flight did not finish within {budget:.0f} s of wall time:\n{graph.log('sim')}"
                                 f"{_part_hint(part)}")
            if rc != 0:
                raise ValueError(f"the sim node {exit_description(rc)}:\n{graph.log('sim')}{_part_hint(part)}")
            codes = {"sim": rc}
            codes.update(graph.stop(["recorder"], timeout=10.0))
            codes.update(graph.stop())
            pids = {n: p.pid for n, p in graph.procs.items()}
            if codes.get("recorder") not in (0,):
                raise ValueError(f"the recorder {exit_description(codes.get('recorder', -9))}:\n"
                                 f"{graph.log('recorder')}{_part_hint(part)}")
    except KeyboardInterrupt:
        # Ctrl-C: the Graph has stopped every node; a recorder that closed its file cleanly
        # leaves a shortened but complete run.
        rec = graph.procs.get("recorder")
        if rec is not None and rec.returncode == 0 and part.exists():
            part.replace(out)
            print(f"birotor fly: interrupted; the run so far is in {out}", file=sys.stderr)
        raise
    if os.path.lexists(out):  # (said: a run file of the same name, e.g. an earlier flight's, is gone now)
        print(f"birotor fly: replaced the previous {out}", file=sys.stderr)
    part.replace(out)
    return FlyResult(out=out, domain_id=domain, wall_time=time.monotonic() - started, exit_codes=codes,
                     rss_mb=peak, pids=pids)


class ProgressEcho:
    """A :func:`fly` monitor for the command line: the sim's progress lines (every 5 wall seconds of a
    run, ``sim_node.node.PROGRESS_LOG_S``) on stderr, so a long flight is not a silent one."""

    def __init__(self, out: Any = None, every: float = 1.0) -> None:
        self.out, self.every = out, every
        self._next = 0.0
        self._last = ""

    def __call__(self, graph: Any) -> None:
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + self.every
        lines = [line for line in graph.log("sim").splitlines() if "progress: " in line]
        if lines and lines[-1] != self._last:
            self._last = lines[-1]
            print(f"birotor fly: {lines[-1].split('progress: ', 1)[1]}", file=self.out or sys.stderr, flush=True)


# The sim's counters (SimCounters' int fields) and the figures its report adds (SimCore.report).
_COUNTS = tuple(f.name for f in fields(SimCounters) if f.type in ("int", int))
_FIGURES = ("steps_per_second", "latency_p50_ms", "latency_p99_ms", "jitter_p50_ms", "jitter_p99_ms")


def graph_summary(final: dict[str, str], mode: str, result: FlyResult) -> dict[str, Any]:
    """The sim's last ``/diagnostics`` report (strings, as diagnostic_msgs carries them) as JSON
    numbers: counts as ints, rates and percentiles as floats, None where the report lacks one."""

    def number(key: str, kind: type) -> Any:
        try:
            return kind(final[key])
        except (KeyError, ValueError):
            return None

    out: dict[str, Any] = {"mode": mode, "domain_id": result.domain_id}
    out.update({k: number(k, int) for k in _COUNTS})
    out.update({k: number(k, float) for k in _FIGURES})
    out["wall_time"] = round(result.wall_time, 3)
    return out


def run(args: argparse.Namespace) -> int:
    from birotor.graph import sim_diagnostics
    from runlog.metrics import evaluate
    from runlog.reader import read_run

    plan = plan_from_args(args)
    if args.logs is not None and (args.logs.exists() or args.logs.is_symlink()) and not args.logs.is_dir():
        raise ValueError(f"--logs {args.logs}: not a directory (the nodes' logs and parameter files go there)")

    # SIGTERM raises birotor.cli.Terminated, a KeyboardInterrupt: the Graph context stops every node on
    # the way out, as for Ctrl-C.
    echo = ProgressEcho()
    if args.logs is not None:
        result = fly(plan, args.logs, monitor=echo)
    else:
        with tempfile.TemporaryDirectory(prefix="birotor-fly-") as tmp:
            result = fly(plan, Path(tmp), monitor=echo)
    diags = sim_diagnostics(result.out)
    final = diags[-1] if diags else {}
    evaluation = evaluate(read_run(result.out))
    evaluation["graph"] = graph_summary(final, plan.mode, result)
    if args.json:
        from training.export import json_safe

        print(json.dumps(json_safe(evaluation)))
        return 0
    from birotor.commands.evaluate import table

    g = evaluation["graph"]
    timing = (f"{g['missed_steps']} missed, jitter p99 {g['jitter_p99_ms']} ms, latency p99 {g['latency_p99_ms']} ms"
              if plan.mode == "realtime" else f"{g['late_steps']} late")
    swap = f", swapped to {plan.swap_to} at {plan.swap_at:g} s" if plan.swap_to else ""
    print(f"fly {plan.mode} on ROS_DOMAIN_ID {result.domain_id}: {g['steps']} steps, {timing}, "
          f"{g['rejected_commands']} rejected commands, {g['motor_cut_steps']} motor-cut steps, "
          f"{g['steps_per_second']} steps/s{swap}; {result.wall_time:.1f} s wall -> {result.out}", file=sys.stderr)
    print(table([evaluation]))
    return 0
