"""The thesis's experiments (ch. 6; SPEC.md section 5) from run files, beside the thesis's numbers.

The user's question is "which controller is better, with or without the tail, and by how
much". Every case runs in three phases, and only the first one touches a simulator:

1. **fly**: one run file (MCAP) per episode, either in this process
   (:func:`controller_nodes.runner.run` + :func:`runlog.rollout.write_trajectory`, a process
   pool of at most 2) or through the ROS graph of ``birotor fly`` (:mod:`birotor.graph`);
2. **evaluate**: every file is read back with :func:`runlog.reader.read_run` and scored with
   :func:`runlog.metrics.evaluate` - the report's numbers come from the files alone;
3. **report**: tables (ours beside the thesis's), figures and ``report.md``.

All of it is written into a staging folder inside ``--out`` and replaces the previous case's
outputs there (``runs/``, ``plots/``, ``rollout_reference/``, ``report.md``, ``results.json``) only
once complete (:class:`StagedOutput`); other files in ``--out`` are left alone, and an interrupted
or failed run leaves ``--out`` as it was.

The cases:

* **Case 1** (thesis 6.2, Figs. 6.2-6.15, Table 6.2): the horizontal step from (2, 0) for 4 s,
  every vehicle (no tail, tail) and every available controller: PD always, a policy when
  one is shipped for that vehicle (preferring point-to-point training, as the thesis does).
* **Case 2** (thesis 6.3, Figs. 6.16-6.18, Table 6.3): ``episodes`` (100) starts drawn from
  ``InitialStateDistribution.vanilla(3.0)`` with the fixed seed :data:`CASE2_SEED`; the same
  start positions for every vehicle and controller. Policies preferably vanilla-trained.
* **Case 3** (thesis 6.4, Figs. 6.20, 6.22): the vanilla and the curriculum policy (no tail)
  from (2, 0) for 5 s; both kinds must exist. Every vanilla and every curriculum policy without
  tail flies (the shipped vanilla ones: Case 2's, and one trained with the curriculum's recipe,
  so that only the strategy differs), each curriculum one compared with each vanilla one; the
  table names each recipe. Where a strategy has several, the first by name flies under the
  strategy's label, the others under their file names.

Decisions where the thesis is silent (documented in the report too):

* Case 2's mean settling time is over the episodes that settle (the 2 % band of
  ``|p(t)|/|p(0)|`` is entered and never left before the run ends); the share that settles
  and the share that leaves the 10 m box are reported beside it.
* An episode that leaves the box ends there (4.20); for the mean +/- std curves its last
  normalized error is held to the end of the run, so every time step averages over all
  episodes (an escaped episode keeps counting as far away, not as vanished).
* Policies are found by their description (``vehicle.tail``, ``training.config.strategy``),
  not by their file names; among several of the same kind the first by name is used (except
  in Case 3, above).
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from controller_nodes.base import CONTROLLER_KINDS, Controller, build_controller
from sim_node.params import SimConfig, VehicleParams, control_steps, makes_no_step
from sim_node.task import InitialStateDistribution
from training.export import FORMAT as POLICY_FORMAT
from training.export import json_safe

CASES = (1, 2, 3)
VIAS = ("rollout", "fly")
CASE1_START = (2.0, 0.0)
CASE3_START = (2.0, 0.0)
DEFAULT_DURATION = {1: 4.0, 2: 4.0, 3: 5.0}  # s: thesis 6.2 and 6.3 observe 4 s, 6.4 five
CASE2_EPISODES = 100
CASE2_P_MAX = 3.0
CASE2_SEED = 6316  # fixed and documented: thesis Fig. 6.16's starting points are not published
MAX_WORKERS = 2  # the machine's two cores
GOAL = (0.0, 0.0)
VEHICLES = ("no_tail", "tail")

# Which training strategy each case prefers for its policy, best first (thesis 6.2: p2p; 6.3: vanilla).
POLICY_PREFERENCE = {1: ("p2p", "vanilla", "curriculum"), 2: ("vanilla", "curriculum", "p2p")}

# --- the thesis's numbers (SPEC.md section 5) -------------------------------------------------
THESIS_CASE1_SETTLING_X = {("pd", "no_tail"): 1.427, ("pd", "tail"): 1.545, ("policy", "tail"): 1.465}
THESIS_TABLE_6_2 = {  # steady-state errors of the point-to-point policies
    "no_tail": {"p_x": -0.146, "p_y": 0.010, "theta": 0.0},
    "tail": {"p_x": 0.032, "p_y": 0.143, "theta": 0.0, "phi": -0.113},
}
THESIS_TABLE_6_3 = {
    ("pd", "no_tail"): 1.61, ("policy", "no_tail"): 2.02, ("pd", "tail"): 1.61, ("policy", "tail"): 1.86,
}
THESIS_CASE3 = {
    "vanilla": "a significant steady-state error (Fig. 6.20)",
    "curriculum": "settles in less than 1 s, much less steady-state error (Fig. 6.22)",
}


def vehicle_key(tail: bool) -> str:
    return "tail" if tail else "no_tail"


# --- what flies ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class ControllerChoice:
    """One controller for one vehicle: the shipped PD gains, or a policy file."""

    kind: str  # "pd" | "policy"
    tail: bool
    policy_path: Path | None = None
    strategy: str | None = None
    name: str | None = None  # tells apart two policies of one strategy (Case 3's vanillas): the file's stem
    training: dict = field(default_factory=dict, compare=False)  # the policy's training config (Case 3's pairs)

    def __post_init__(self) -> None:
        if self.kind not in CONTROLLER_KINDS:
            raise ValueError(f"controller kind must be one of {CONTROLLER_KINDS}, got {self.kind!r}")
        if (self.kind == "policy") != (self.policy_path is not None):
            raise ValueError("a policy controller needs its policy file, a PD controller none")

    @property
    def vehicle(self) -> VehicleParams:
        return VehicleParams.for_tail(self.tail)

    @property
    def label(self) -> str:
        """File-name friendly: ``pd_no_tail``, ``policy_vanilla_tail`` (``policy_<name>`` when named)."""
        if self.kind == "policy" and self.name:
            return f"policy_{self.name}"
        middle = f"_{self.strategy}" if self.kind == "policy" and self.strategy else ""
        return f"{self.kind}{middle}_{vehicle_key(self.tail)}"

    @property
    def title(self) -> str:
        """Human readable: ``PD, no tail``, ``PPO (vanilla), tail``."""
        name = "PD" if self.kind == "pd" else f"PPO ({self.strategy or 'unknown training'})"
        if self.kind == "policy" and self.name:
            name = f"PPO ({self.strategy or 'unknown training'}, {self.name})"
        return f"{name}, {'tail' if self.tail else 'no tail'}"

    def build(self, config: SimConfig) -> Controller:
        """PD with the shipped gains, or the policy of its file (controller_nodes.base.build_controller)."""
        return build_controller(self.kind, self.vehicle, config, policy_file=self.policy_path)


@dataclass(frozen=True)
class PolicyFile:
    path: Path
    tail: bool
    strategy: str | None
    config: dict = field(default_factory=dict, compare=False)  # the description's training.config


# Training options that belong to the strategy itself (and provenance), not to the recipe both
# strategies of a comparison share: the curriculum's budget scales its own schedule, and the seed
# names one run of a recipe (each strategy's shipped seed is the best of its own runs).
STRATEGY_KEYS = frozenset({"strategy", "timesteps", "budget", "schedule", "total_timesteps", "requested_timesteps",
                           "trained_timesteps", "command", "resumed_from", "stage_reset_std", "seed"})


def same_recipe(a: dict, b: dict) -> bool:
    """Two training configs differ in the strategy only (on the options both record: a
    description written by an older version has fewer). Empty configs are never the same."""
    keys = (set(a) & set(b)) - STRATEGY_KEYS
    return bool(keys) and all(a[k] == b[k] for k in keys)


SELECTION_WORDS = {"return20": "best of the last 20 training episodes", "eval": "best validation return",
                   "settling": "best validation settling time"}


def recipe_text(config: dict) -> str:
    """The training recipe of a policy description's ``training.config`` in a few words: what
    sets two policies of one strategy apart (exploration, step size, selection, steps)."""
    if not config:
        return ""
    words = ["gSDE" if config.get("use_sde") else "Gaussian noise",
             "step size annealed" if config.get("lr_schedule") == "linear" else "constant step size"]
    if config.get("strategy") == "curriculum" and config.get("stage_reset_std") in ("first", "none"):
        words.append("std reset on leaving p_max 0 only" if config["stage_reset_std"] == "first"
                     else "std never reset")
    if isinstance(config.get("final_std"), int | float):
        words.append(f"std capped to {config['final_std']:g} at the end")
    if config.get("select") in SELECTION_WORDS:
        words.append(SELECTION_WORDS[config["select"]])
    steps = config.get("total_timesteps") or config.get("timesteps")
    if isinstance(steps, int | float) and steps > 0:
        words.append(f"{steps / 1e6:g} M steps")
    return ", ".join(words)


def find_policies(policy_dir: Path) -> list[PolicyFile]:
    """Every policy in ``policy_dir`` (by its ``.json`` description), sorted by file name.

    A ``.json`` is a policy description when its format says so or a ``.npz`` of the same name
    lies beside it; other JSON files (a run's ``config.json``, ``results.json``) are not policies
    and are skipped. A damaged description (unreadable, not JSON, another format, no vehicle) is a
    ValueError naming the file, as ``birotor rollout`` reports it, before any run flies; loading
    the chosen policy later reports any other defect with
    :func:`controller_nodes.policy.load_policy_controller`'s message.
    """
    found: list[PolicyFile] = []
    if not policy_dir.is_dir():
        return found
    for json_path in sorted(policy_dir.glob("*.json")):
        npz = json_path.with_suffix(".npz")
        paired = npz.is_file()
        try:
            desc = json.loads(json_path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            if not paired:
                continue  # not a policy's description
            raise ValueError(f"policy description {json_path} is not valid JSON: {exc}") from exc
        is_policy = isinstance(desc, dict) and desc.get("format") == POLICY_FORMAT
        if not is_policy:
            if not paired:
                continue
            got = desc.get("format") if isinstance(desc, dict) else type(desc).__name__
            raise ValueError(f"policy description {json_path} has format {got!r}, expected {POLICY_FORMAT!r}")
        if not isinstance(desc.get("vehicle"), dict):
            raise ValueError(f"policy description {json_path} lacks the 'vehicle' entry (a mapping)")
        training: dict = desc["training"] if isinstance(desc.get("training"), dict) else {}
        config: dict = training["config"] if isinstance(training.get("config"), dict) else {}
        strategy = config.get("strategy")
        found.append(PolicyFile(npz, bool(desc["vehicle"].get("tail", False)), strategy if strategy else None, config))
    return found


def policy_recipe(npz_path: Path | None) -> str:
    """:func:`recipe_text` of the policy file's description ("" if it cannot be read)."""
    if npz_path is None:
        return ""
    try:
        desc = json.loads(npz_path.with_suffix(".json").read_text())
        config = desc["training"]["config"]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError):
        return ""
    return recipe_text(config) if isinstance(config, dict) else ""


def pick_policy(policies: Sequence[PolicyFile], tail: bool, preference: Sequence[str]) -> PolicyFile | None:
    """The first policy for ``tail`` in order of the preferred strategies, then any other."""
    mine = [p for p in policies if p.tail == tail]
    for strategy in preference:
        for p in mine:
            if p.strategy == strategy:
                return p
    return mine[0] if mine else None


# --- options ------------------------------------------------------------------------------------
def _parse_choices(text: str, option: str, choices: Sequence[str], what: str) -> list[str]:
    """Comma-separated entries of ``choices``; ValueError naming the option and a bad entry."""
    items = [s.strip() for s in str(text).split(",") if s.strip()]
    if not items:
        raise ValueError(f"{option} needs at least one of {', '.join(choices)}, got {text!r}")
    for item in items:
        if item not in choices:
            raise ValueError(f"{option}: unknown {what} {item!r}; choose from {', '.join(choices)}")
    return items


def parse_vehicles(text: str) -> tuple[str, ...]:
    """``"no_tail,tail"`` -> ``("no_tail", "tail")`` (always in that order); ValueError naming a bad entry."""
    items = _parse_choices(text, "--vehicles", VEHICLES, "vehicle")
    return tuple(v for v in VEHICLES if v in items)


def parse_controllers(text: str) -> tuple[str, ...]:
    """``"pd,policy"`` -> ``("pd", "policy")`` (the order given, duplicates dropped); ValueError naming a bad entry."""
    return tuple(dict.fromkeys(_parse_choices(text, "--controllers", CONTROLLER_KINDS, "controller")))


@dataclass(frozen=True)
class CaseOptions:
    """What ``birotor cases`` was asked to do; validated on construction."""

    case: int
    out: Path
    via: str = "rollout"
    controllers: tuple[str, ...] = CONTROLLER_KINDS
    controllers_given: bool = False  # the user named them: a missing policy is then an error
    vehicles: tuple[str, ...] = VEHICLES
    episodes: int = CASE2_EPISODES
    seed: int = CASE2_SEED
    duration: float | None = None
    policy_dir: Path | None = None
    jobs: int = MAX_WORKERS
    plots: bool = True
    command: str = ""

    def __post_init__(self) -> None:
        if self.case not in CASES:
            raise ValueError(f"unknown case {self.case!r}: the thesis's experiments are cases 1, 2 and 3")
        if self.via not in VIAS:
            raise ValueError(f"--via must be one of {', '.join(VIAS)}, got {self.via!r}")
        for c in self.controllers:
            if c not in CONTROLLER_KINDS:
                raise ValueError(f"unknown controller {c!r}; choose from {', '.join(CONTROLLER_KINDS)}")
        if not self.controllers:
            raise ValueError("at least one controller is needed")
        if isinstance(self.episodes, bool) or not isinstance(self.episodes, int) or self.episodes < 1:
            raise ValueError(f"--episodes must be a whole number >= 1, got {self.episodes!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"--seed must be a whole number >= 0, got {self.seed!r}")
        if self.duration is not None and not (math.isfinite(self.duration) and 0 < self.duration <= 60):
            raise ValueError(f"--duration must be a number of seconds in (0, 60], got {self.duration!r}")
        if self.duration is not None and makes_no_step(self.duration, SimConfig().dt):
            raise ValueError(f"--duration {self.duration} s is shorter than one control step")
        if not 1 <= self.jobs <= MAX_WORKERS:
            raise ValueError(f"--jobs must be 1 or {MAX_WORKERS}, got {self.jobs!r}")
        if not self.vehicles or any(v not in VEHICLES for v in self.vehicles):
            raise ValueError(f"vehicles must be a non-empty subset of {VEHICLES}, got {self.vehicles!r}")
        if self.case == 3 and "no_tail" not in self.vehicles:
            raise ValueError("case 3 flies the vehicle without tail (thesis 6.4): --vehicles must include no_tail")
        if self.case == 3 and "policy" not in self.controllers:
            raise ValueError("case 3 compares two policies (vanilla and curriculum): --controllers must include policy")

    @property
    def run_duration(self) -> float:
        return self.duration if self.duration is not None else DEFAULT_DURATION[self.case]

    @property
    def policies_dir(self) -> Path:
        if self.policy_dir is not None:
            return self.policy_dir
        from controller_nodes.policy import POLICY_DIR

        return POLICY_DIR


# --- episodes -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Episode:
    """One run to fly and record (picklable: it crosses into the worker processes)."""

    case: int
    index: int
    choice: ControllerChoice
    start: tuple[float, ...]
    duration: float
    path: Path
    seed: int | None


@dataclass(frozen=True)
class Produced:
    path: Path
    messages: int
    bytes: int
    seconds: float  # CPU seconds of simulation + writing, this episode


def produce_in_process(episode: Episode) -> Produced:
    """Fly one episode in this process and write its run file (atomically: under a temporary name, renamed)."""
    from controller_nodes.runner import run as run_loop
    from runlog.metadata import run_metadata
    from runlog.rollout import write_trajectory
    from runlog.writer import StagedFile

    started = time.process_time()  # CPU of this process: the machine may be shared
    config = SimConfig()
    controller = episode.choice.build(config)
    vehicle = controller.vehicle
    start = np.asarray(episode.start, dtype=float)
    traj = run_loop(controller, start, duration=episode.duration, goal=GOAL, config=config)
    metadata = run_metadata(
        vehicle, controller.describe(), start, GOAL, seed=episode.seed, mode="rollout", config=config,
        duration=episode.duration, extra={"case": {"number": episode.case, "episode": episode.index,
                                                   "label": episode.choice.label}},
    )
    # Under a name of its own beside the file (runlog.writer.StagedFile), renamed once complete: no
    # other file (a RUN.mcap.part a cut-short flight left) is touched, and the rosbag2 record names
    # the file by its final name.
    with StagedFile(episode.path, what="run file") as staged:
        stats = write_trajectory(staged.path, traj, metadata, dt=config.dt)
        staged.commit()
    return Produced(episode.path, stats.messages, stats.bytes, time.process_time() - started)


@dataclass
class FileResult:
    """The metrics of one run file, read back from the file alone."""

    path: Path
    metrics: dict[str, Any]
    mode: str
    times: np.ndarray  # state times, s
    normalized_error: np.ndarray | None  # |p(t)|/|p(0)| (thesis Case 2)
    messages: int
    seconds: float  # CPU seconds of read + evaluate (one core)


def evaluate_file(path: Path) -> FileResult:
    """:func:`runlog.reader.read_run` + :func:`runlog.metrics.evaluate` of one file."""
    from runlog.metrics import evaluate, normalized_position_error
    from runlog.reader import read_run

    started = time.process_time()
    run = read_run(path)
    metrics = evaluate(run)
    curve = None
    if len(run.state):
        curve = normalized_position_error(run.state.values[:, :2], run.goal)
    mode = str(run.metadata.get("mode", "unknown"))
    return FileResult(Path(path), metrics, mode, run.state.t, curve, run.messages_read, time.process_time() - started)


def _map(fn: Callable, items: Sequence, jobs: int, progress: Callable[[int], None]) -> list:
    """``[fn(x) for x in items]``, on a fork pool of ``jobs`` processes when that helps; in order."""
    results: list = []
    if jobs <= 1 or len(items) < 4:
        for item in items:
            results.append(fn(item))
            progress(len(results))
        return results
    # fork: the children inherit the loaded modules (no second ROS wheel bootstrap, no re-import).
    # One item a task (a rollout or a file, 10-100 ms: the overhead is small) and workers that leave the
    # signals to the parent: an interrupt then waits for the items running only.
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("fork"), initializer=_worker_signals)
    try:
        for result in pool.map(fn, items):
            results.append(result)
            progress(len(results))
    finally:
        # On an interrupt the items not yet started are dropped (the `with` form's shutdown ran every
        # submitted one first, and workers that had inherited the parent's SIGTERM handler ran on).
        # Stopping the running ones too broke the pool, and Python 3.11's executor then printed an
        # InvalidStateError traceback for the cancelled items (seen under load).
        pool.shutdown(wait=True, cancel_futures=True)
    return results


def _worker_signals() -> None:
    """A case's pool worker: Ctrl-C (which reaches the whole process group) is the parent's to handle,
    and SIGTERM ends the worker (the default, not the parent's handler inherited by the fork, which
    raised where the worker stood and let it run on): a worker stays killable should its parent die."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class Progress:
    """One line per ~10 % of a phase, flushed (long cases must show they are alive)."""

    def __init__(self, what: str, total: int, stream=None) -> None:
        self.what, self.total = what, total
        self.stream = stream or sys.stdout
        self.started = time.perf_counter()
        self.step = max(1, total // 10)

    def __call__(self, done: int) -> None:
        if done == self.total or done % self.step == 0:
            print(f"  {self.what}: {done}/{self.total} ({time.perf_counter() - self.started:.1f} s)",
                  file=self.stream, flush=True)


# --- the cases: which episodes ----------------------------------------------------------------
@dataclass
class Plan:
    """The episodes of a case, grouped by controller choice, and what was left out and why."""

    groups: dict[str, list[Episode]] = field(default_factory=dict)  # label -> episodes
    choices: dict[str, ControllerChoice] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def case2_starts(episodes: int, seed: int, p_max: float = CASE2_P_MAX) -> np.ndarray:
    """(episodes, 2) start positions from the vanilla distribution (4.18/4.19), seeded."""
    rng = np.random.default_rng(seed)
    dist = InitialStateDistribution.vanilla(p_max)
    vehicle = VehicleParams.no_tail()
    return np.array([dist.sample(rng, vehicle)[:2] for _ in range(episodes)])


def _start_state(tail: bool, position: Sequence[float]) -> tuple[float, ...]:
    state = np.zeros(VehicleParams.for_tail(tail).state_dim)
    state[:2] = position
    return tuple(float(v) for v in state)


def plan_case(options: CaseOptions, runs_dir: Path) -> Plan:
    """Which controllers fly which starts; raises ValueError when the case cannot run at all."""
    plan = Plan()
    policies = find_policies(options.policies_dir) if "policy" in options.controllers else []
    duration = options.run_duration
    if options.case == 3:
        chosen: dict[str, list[PolicyFile]] = {}
        for strategy in ("vanilla", "curriculum"):
            match = [p for p in policies if not p.tail and p.strategy == strategy]
            if not match:
                raise ValueError(
                    f"case 3 needs a {strategy}-trained policy for the vehicle without tail in {options.policies_dir} "
                    f"(a .npz + .json whose description says tail false and strategy {strategy!r}); "
                    f"found {[p.path.name + f' ({vehicle_key(p.tail)}, {p.strategy})' for p in policies] or 'none'}. "
                    f"Train it with: birotor train --strategy {strategy}"
                )
            # Every policy of either strategy flies (a second one named by its file): each curriculum
            # policy is compared with each vanilla one, and a pair trained with the same recipe (only
            # the strategy differs, same_recipe) is the comparison of the strategies alone.
            chosen[strategy] = match
        for strategy, pfs in chosen.items():
            for k, pf in enumerate(pfs):
                choice = ControllerChoice("policy", False, pf.path, strategy, pf.path.stem if k else None, pf.config)
                # A second one is named by its file, which may be the first one's label (a_vanilla and
                # vanilla_no_tail): refused, not one run silently replacing the other.
                if choice.label in plan.choices:
                    raise ValueError(f"case 3: {pf.path} and {plan.choices[choice.label].policy_path} would both fly "
                                     f"as {choice.label}; rename one of them")
                path = runs_dir / f"{choice.label}.mcap"
                plan.choices[choice.label] = choice
                plan.groups[choice.label] = [
                    Episode(3, 0, choice, _start_state(False, CASE3_START), duration, path, None)]
        return plan

    starts = case2_starts(options.episodes, options.seed) if options.case == 2 else np.array([CASE1_START])
    missing: list[str] = []
    for tail in (vk == "tail" for vk in options.vehicles):
        for kind in options.controllers:
            if kind == "pd":
                choice = ControllerChoice("pd", tail)
            else:
                picked = pick_policy(policies, tail, POLICY_PREFERENCE[options.case])
                if picked is None:
                    missing.append(vehicle_key(tail))
                    plan.notes.append(
                        f"no policy for the vehicle {'with' if tail else 'without'} tail in {options.policies_dir}: "
                        "its policy runs are left out"
                    )
                    continue
                choice = ControllerChoice("policy", tail, picked.path, picked.strategy)
                preferred = POLICY_PREFERENCE[options.case][0]
                if picked.strategy != preferred:
                    plan.notes.append(
                        f"{choice.title}: the thesis uses a {preferred}-trained policy here; none is shipped "
                        f"for this vehicle, so {picked.path.name} ({picked.strategy}) flies instead"
                    )
            if options.case == 1:
                eps = [Episode(1, 0, choice, _start_state(tail, starts[0]), duration,
                               runs_dir / f"{choice.label}.mcap", None)]
            else:
                eps = [Episode(2, i, choice, _start_state(tail, p), duration,
                               runs_dir / f"{choice.label}_ep{i:03d}.mcap", options.seed)
                       for i, p in enumerate(starts)]
            plan.choices[choice.label] = choice
            plan.groups[choice.label] = eps
    if options.controllers_given and options.controllers == ("policy",) and len(missing) == len(options.vehicles):
        raise ValueError(
            f"--controllers policy: no policy file (.npz + .json) in {options.policies_dir} for "
            + ("either vehicle" if len(missing) > 1 else f"the vehicle {missing[0]}")
        )
    if not plan.groups:
        raise ValueError("nothing to fly: no controller is available")
    # Fail before any work if a chosen policy does not load (hash, shapes, vehicle...).
    for choice in plan.choices.values():
        if choice.kind == "policy":
            choice.build(SimConfig())
    return plan


# --- the flying phase -------------------------------------------------------------------------
def fly_available() -> bool:
    """Whether the ROS graph of ``birotor fly`` is in this install (birotor/graph.py and its command)."""
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in ("birotor.graph", "birotor.commands.fly"))


def produce(plan: Plan, options: CaseOptions, log=print) -> dict[str, Any]:
    """Fly every episode of ``plan`` (in process, or through the ROS graph); returns timing figures."""
    episodes = [e for eps in plan.groups.values() for e in eps]
    started = time.perf_counter()
    if options.via == "rollout":
        log(f"case {options.case}: flying {len(episodes)} episode(s) in process "
            f"({min(options.jobs, len(episodes))} process(es))", flush=True)
        produced = _map(produce_in_process, episodes, options.jobs, Progress("simulate + write", len(episodes)))
    else:
        log(f"case {options.case}: flying {len(episodes)} episode(s) through the ROS graph (birotor fly, lockstep), "
            "one graph at a time", flush=True)
        produced = produce_via_fly(episodes)
    wall = time.perf_counter() - started
    messages = sum(p.messages for p in produced)
    cpu = sum(p.seconds for p in produced)
    log(f"case {options.case}: {len(produced)} run file(s), {messages} messages, "
        f"{sum(p.bytes for p in produced) / 1e6:.1f} MB in {wall:.1f} s wall"
        + (f", {cpu:.1f} CPU-s (simulation + writing)" if options.via == "rollout" else " (ROS graph)"), flush=True)
    return {"files": len(produced), "messages": messages, "seconds": wall, "cpu_seconds": cpu,
            "bytes": sum(p.bytes for p in produced)}


def produce_via_fly(episodes: Sequence[Episode]) -> list[Produced]:
    """Each episode through the ROS graph of ``birotor fly`` (sim, controller, mux, recorder processes),
    in lockstep; one graph at a time (each has its own free DDS domain)."""
    import tempfile

    from birotor.commands.fly import ControllerSpec, FlyPlan, fly

    out: list[Produced] = []
    progress = Progress("fly (ROS graph)", len(episodes))
    for ep in episodes:
        choice = ep.choice
        spec = ControllerSpec(choice.kind, choice.kind, "",
                              "" if choice.policy_path is None else str(Path(choice.policy_path).resolve()))
        # fly itself records into RUN.mcap.part (claimed exclusively: never one a cut-short flight
        # left) and renames it once complete; its rosbag2 record names RUN.mcap.
        # lockstep_timeout: an experiment's flight must be the in-process one step by step; a machine busy
        # enough to delay an answer past fly's 1 s would fly that step on the held command instead.
        fly_plan = FlyPlan(vehicle=choice.vehicle, start=ep.start, controllers=(spec,), out=ep.path, goal=GOAL,
                           duration=ep.duration, mode="lockstep", seed=ep.seed, lockstep_timeout=5.0)
        started = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="birotor-cases-") as tmp:
            fly(fly_plan, Path(tmp))
        from runlog.reader import read_run

        messages = read_run(ep.path).messages_read
        out.append(Produced(ep.path, messages, ep.path.stat().st_size, time.perf_counter() - started))
        progress(len(out))
    return out


# --- evaluation phase --------------------------------------------------------------------------
@dataclass
class Evaluated:
    results: dict[str, list[FileResult]]  # label -> per-episode results, in episode order
    seconds: float  # wall
    cpu_seconds: dict[str, float]  # label -> sum of per-file read+evaluate times (one core)
    messages: dict[str, int]


def evaluate_plan(plan: Plan, options: CaseOptions, log=print) -> Evaluated:
    paths = [e.path for eps in plan.groups.values() for e in eps]
    started = time.perf_counter()
    log(f"case {options.case}: evaluating {len(paths)} run file(s) from the files alone", flush=True)
    flat = _map(evaluate_file, paths, options.jobs, Progress("read + evaluate", len(paths)))
    wall = time.perf_counter() - started
    results: dict[str, list[FileResult]] = {}
    i = 0
    for label, eps in plan.groups.items():
        results[label] = flat[i:i + len(eps)]
        i += len(eps)
    cpu = {label: sum(r.seconds for r in rs) for label, rs in results.items()}
    msgs = {label: sum(r.messages for r in rs) for label, rs in results.items()}
    for label, rs in results.items():
        rate = msgs[label] / cpu[label] if cpu[label] > 0 else float("inf")
        problems = sorted({p for r in rs for p in r.metrics.get("problems", [])})
        log(f"  {label}: {len(rs)} file(s), {msgs[label]} messages decoded in {cpu[label]:.2f} s on one core "
            f"({rate:,.0f} messages/s)" + (f"; problems: {problems}" if problems else ""), flush=True)
    return Evaluated(results, wall, cpu, msgs)


# --- aggregates --------------------------------------------------------------------------------
def curve_matrix(results: Sequence[FileResult], dt: float, duration: float) -> tuple[np.ndarray, np.ndarray]:
    """(times, (episodes, steps) normalized errors); a shorter (escaped) run holds its last value."""
    n = control_steps(duration, dt) + 1
    times = np.arange(n) * dt
    rows = []
    for r in results:
        if r.normalized_error is None or len(r.normalized_error) == 0:
            continue
        k = np.clip(np.rint(r.times / dt).astype(int), 0, n - 1)
        row = np.full(n, np.nan)
        row[k] = r.normalized_error
        last = r.normalized_error[-1]
        row[k[-1] + 1:] = last  # 4.20: an episode that left the box ended there
        rows.append(row)
    return times, np.array(rows) if rows else np.zeros((0, n))


def summarize_group(results: Sequence[FileResult]) -> dict[str, Any]:
    """Case 2's Table 6.3 row of one vehicle/controller, from its files' metrics."""
    st = [r.metrics["settling_time"] for r in results]
    settled = [s for s in st if s is not None]
    term = [bool(r.metrics["terminated"]) for r in results]
    rewards = [r.metrics["total_reward"] for r in results if r.metrics["total_reward"] is not None]
    n = len(results)
    return {
        "episodes": n,
        "settled": len(settled),
        "settled_share": len(settled) / n if n else None,
        "left_box": int(sum(term)),
        "left_box_share": sum(term) / n if n else None,
        "settling_time_mean": float(np.mean(settled)) if settled else None,
        "settling_time_std": float(np.std(settled)) if settled else None,
        "settling_time_median": float(np.median(settled)) if settled else None,
        "total_reward_mean": float(np.mean(rewards)) if rewards else None,
    }


# --- formatting ---------------------------------------------------------------------------------
def fmt(value: Any, digits: int = 3, unit: str = "") -> str:
    """The report's number format (tests parse it back): fixed ``digits`` decimals, ``-`` for none."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return f"{value}{unit}"
    v = float(value)
    if not math.isfinite(v):
        return str(v)
    return f"{v:.{digits}f}{unit}"


def pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.0f} %"


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def software() -> dict[str, str]:
    """``birotor.__version__`` and the git commit of the source tree (``+dirty`` with local changes)."""
    from birotor import __version__

    root = Path(__file__).resolve().parents[1]
    commit = "unavailable (not a git checkout)"
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=False)
        if head.returncode == 0:
            commit = head.stdout.strip()
            dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=10, check=False)
            if dirty.returncode == 0 and dirty.stdout.strip():
                commit += " (+ uncommitted changes)"
    except (OSError, subprocess.SubprocessError):
        pass
    return {"version": __version__, "commit": commit}


# --- figures ------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_case1_overlay(runs: dict[str, Any], titles: dict[str, str], path: Path, start_x: float) -> Path:
    """p_x and p_y of every Case-1 run on one figure, with the 2 % band of the 2 m step."""
    plt = _plt()
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 5.5))
    for label, run in runs.items():
        t = run.state.t
        ax1.plot(t, run.state.values[:, 0] - run.goal[0], label=titles[label])
        ax2.plot(t, run.state.values[:, 1] - run.goal[1], label=titles[label])
    band = 0.02 * abs(start_x)
    for y in (band, -band):
        ax1.axhline(y, color="k", lw=0.6, ls=":")
    ax1.set_ylabel("$p_x$ error [m]")
    ax2.set_ylabel("$p_y$ error [m]")
    ax2.set_xlabel("time [s]")
    fig.suptitle("Case 1: horizontal step from (2, 0) (dotted: 2 % band)")
    return _finish(fig, (ax1, ax2), path)


def plot_case2_starts(starts: np.ndarray, path: Path) -> Path:
    """Thesis Fig. 6.16: the random starting points."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.scatter(starts[:, 0], starts[:, 1], s=12)
    ax.plot([0], [0], "r+", ms=12, label="goal")
    ax.set_xlim(-CASE2_P_MAX - 0.2, CASE2_P_MAX + 0.2)
    ax.set_ylim(-CASE2_P_MAX - 0.2, CASE2_P_MAX + 0.2)
    ax.set_aspect("equal")
    ax.set_xlabel("$p_x$ [m]")
    ax.set_ylabel("$p_y$ [m]")
    ax.set_title(f"Case 2: {len(starts)} random starting points (Fig. 6.16)")
    return _finish(fig, (ax,), path)


def plot_case2_curves(curves: dict[str, tuple[np.ndarray, np.ndarray]], titles: dict[str, str], title: str,
                      path: Path) -> Path:
    """Thesis Figs. 6.17/6.18: mean +/- std over episodes of |p(t)|/|p(0)|, one band per controller."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for label, (t, m) in curves.items():
        if m.shape[0] == 0:
            continue
        mean, std = np.nanmean(m, axis=0), np.nanstd(m, axis=0)
        (line,) = ax.plot(t, mean, label=f"{titles[label]} (n = {m.shape[0]})")
        ax.fill_between(t, mean - std, mean + std, color=line.get_color(), alpha=0.25)
    ax.axhline(0.02, color="k", lw=0.6, ls=":", label="2 % band")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(r"normalized position error $|p(t)|/|p(0)|$")
    ax.set_title(title)
    return _finish(fig, (ax,), path)


def plot_case3(runs: dict[str, Any], titles: dict[str, str], path: Path) -> Path:
    """Thesis Figs. 6.20 / 6.22 side by side: positions and velocities of both policies."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(runs), sharey=True, figsize=(6 * len(runs), 4), squeeze=False)
    for ax, (label, run) in zip(axes[0], runs.items(), strict=True):
        t, x = run.state.t, run.state.values
        for i, name in ((0, "$p_x$"), (1, "$p_y$"), (3, "$v_x$"), (4, "$v_y$")):
            ax.plot(t, x[:, i] - (run.goal[i] if i < 2 else 0.0), label=name)
        ax.set_title(titles[label])
        ax.set_xlabel("time [s]")
    axes[0][0].set_ylabel("position [m] / velocity [m/s]")
    fig.suptitle("Case 3: vanilla (Fig. 6.20) vs curriculum (Fig. 6.22) from (2, 0)")
    return _finish(fig, axes[0], path)


def _finish(fig, axes, path: Path) -> Path:
    plt = _plt()
    for ax in axes:
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --- fly vs in process --------------------------------------------------------------------------
def compare_with_rollout(plan: Plan, options: CaseOptions, reference_dir: Path, log=print) -> list[dict[str, Any]]:
    """Re-fly every episode in process into ``reference_dir``; compare states and metrics file to file."""
    from runlog.reader import read_run

    ref_eps = {label: [Episode(e.case, e.index, e.choice, e.start, e.duration, reference_dir / e.path.name, e.seed)
                       for e in eps] for label, eps in plan.groups.items()}
    flat = [e for eps in ref_eps.values() for e in eps]
    log(f"case {options.case}: re-flying {len(flat)} episode(s) in process to compare with the ROS graph", flush=True)
    _map(produce_in_process, flat, options.jobs, Progress("reference rollout", len(flat)))
    rows = []
    for label, eps in plan.groups.items():
        for e, r in zip(eps, ref_eps[label], strict=True):
            a, b = read_run(e.path), read_run(r.path)
            ea, eb = evaluate_file(e.path).metrics, evaluate_file(r.path).metrics
            n = min(len(a.state), len(b.state))
            dmax = float(np.max(np.abs(a.state.values[:n] - b.state.values[:n]))) if n else float("nan")
            keys = ("settling_time_x", "settling_time", "total_reward", "terminated", "steady_state_error")
            differing = [k for k in keys if ea.get(k) != eb.get(k)]
            rows.append({"label": label, "episode": e.index, "fly": str(e.path), "rollout": str(r.path),
                         "states_fly": len(a.state), "states_rollout": len(b.state), "max_abs_state_diff": dmax,
                         "metrics_differing": differing,
                         "equal": len(a.state) == len(b.state) and dmax == 0.0 and not differing})
    return rows


# --- the whole case -----------------------------------------------------------------------------
@dataclass
class CaseResult:
    report: Path
    results_json: Path
    plots: list[Path]
    runs: list[Path]
    tables: str  # the report's tables, also printed


# What a case writes in --out, each replaced as a whole by the next run of a case there (a name
# this run does not write, e.g. plots/ under --no-plots, is removed: it would describe another
# run). Anything else in --out (a user's notes) is left alone. The report last: it is what a
# reader opens, so it appears only once everything it links to is in place.
OUTPUT_NAMES = ("runs", "plots", "rollout_reference", "results.json", "report.md")
STAGING_PREFIX = ".cases-staging."
PREVIOUS_PREFIX = ".cases-previous."


@contextmanager
def _signals_deferred() -> Iterator[None]:
    """Hold a SIGINT (Ctrl-C) or SIGTERM until the block is done, then raise KeyboardInterrupt (for SIGTERM
    its subclass :class:`birotor.cli.Terminated`, exit 143): the few
    renames that swap a case's outputs (and their rollback) are not cut in half. Elsewhere than in the
    main thread (where no signal handler can be set) the block just runs."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    held = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.getsignal(s) for s in held}
    try:
        for s in held:
            signal.signal(s, lambda signum, frame: caught.append(signum))
        yield
    finally:
        for s, old in previous.items():  # (None: a handler not set from Python; the default then)
            signal.signal(s, old if old is not None else signal.SIG_DFL)
    if caught:
        from birotor.cli import Terminated

        raise Terminated if caught[0] == signal.SIGTERM else KeyboardInterrupt


class StagedOutput:
    """A case's outputs built in a fresh staging folder inside ``out`` and swapped in once complete.

    The folder (``out/.cases-staging.XXXX.tmp``, :func:`tempfile.mkdtemp`: it can be nothing that is
    there) is inside ``out`` rather than beside it so that it is certainly on ``out``'s file system
    (every rename is atomic, also when ``out`` is a mount point) and so that making it is the check
    that ``out`` itself can be written, before any work. Every file of the run goes there under its
    final name relative to ``out`` (``runs/pd_no_tail.mcap``, ``plots/...``, ``report.md``, ...).

    :meth:`commit` replaces :data:`OUTPUT_NAMES` in ``out`` with the staged ones (the previous ones are
    first moved aside, then removed; on an error the previous ones are put back) and leaves every other
    file of ``out`` alone. :meth:`close` (or leaving the ``with`` block) removes the staging folder with
    whatever is in it, and, when nothing was committed, the directories this object made for ``out``
    (if still empty): an interrupted or failed run leaves ``out`` as it was.

    While it is open it holds an exclusive lock (``flock``) on ``out`` itself (no lock file is left): a
    second ``birotor cases`` into the same folder is refused at once instead of swapping its outputs in
    between the first one's.
    """

    def __init__(self, out: str | Path, what: str = "--out") -> None:
        self.out = Path(out)
        self.what = what
        if os.path.lexists(self.out) and not self.out.is_dir():
            raise ValueError(f"{what} {self.out} exists and is not a directory")
        self._made: list[Path] = []  # the directories made for out, deepest first
        p = self.out
        while not os.path.lexists(p) and p != p.parent:
            self._made.append(p)
            p = p.parent
        self.committed = False
        self._lock: int | None = None
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            self._lock = os.open(self.out, os.O_RDONLY | os.O_DIRECTORY)
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            self.dir = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, suffix=".tmp", dir=self.out))
        except BlockingIOError:
            self._unlock()
            raise ValueError(f"{what} {self.out} is in use by another `birotor cases` run (it holds the folder's "
                             "lock until its outputs are in place): wait for it, or give another --out") from None
        except OSError as exc:
            self._unlock()
            self._remove_made()
            raise ValueError(f"cannot write {what} {self.out}: {exc.strerror or exc}") from None

    def leftovers(self) -> list[Path]:
        """Staging and previous-output folders in ``out`` other than this run's: left by a run that was
        killed (SIGKILL, a power cut) before it could remove them; a previous-output folder holds outputs
        it had moved aside while swapping. Nothing else uses them while this run holds the lock, but
        they are the user's to look at (a killed flight's ``.part`` can be recovered), so they are named,
        not removed."""
        return sorted(p for p in self.out.iterdir() if p != self.dir and p.is_dir() and not p.is_symlink()
                      and p.name.startswith((STAGING_PREFIX, PREVIOUS_PREFIX)) and p.name.endswith(".tmp"))

    def final(self, path: str | Path) -> Path:
        """Where ``path`` (inside the staging folder) will be once committed; any other path unchanged."""
        path = Path(path)
        try:
            return self.out / path.relative_to(self.dir)
        except ValueError:
            return path

    def commit(self) -> list[str]:
        """Replace the case's outputs in ``out`` by the staged ones (see the class doc); returns the
        names of the previous ones that were replaced or removed."""
        with _signals_deferred():
            try:
                previous = Path(tempfile.mkdtemp(prefix=PREVIOUS_PREFIX, suffix=".tmp", dir=self.out))
            except OSError as exc:
                raise ValueError(f"cannot write {self.what} {self.out}: {exc.strerror or exc}") from None
            moved_old: list[str] = []
            moved_new: list[str] = []
            try:
                for name in OUTPUT_NAMES:
                    if os.path.lexists(self.out / name):
                        os.replace(self.out / name, previous / name)
                        moved_old.append(name)
                for name in OUTPUT_NAMES:
                    if os.path.lexists(self.dir / name):
                        os.replace(self.dir / name, self.out / name)
                        moved_new.append(name)
            except BaseException:
                for name in reversed(moved_new):
                    os.replace(self.out / name, self.dir / name)
                for name in reversed(moved_old):
                    os.replace(previous / name, self.out / name)
                shutil.rmtree(previous, ignore_errors=True)
                raise
            self.committed = True
            shutil.rmtree(previous, ignore_errors=True)
        self.close()
        return moved_old

    def close(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)
        if not self.committed:
            self._remove_made()
        self._unlock()

    def _unlock(self) -> None:
        if self._lock is not None:
            os.close(self._lock)  # (releases the flock)
            self._lock = None

    def _remove_made(self) -> None:
        for d in self._made:
            try:
                d.rmdir()
            except OSError:  # gone already, or no longer empty (something else was put there): kept
                break

    def __enter__(self) -> StagedOutput:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_case(options: CaseOptions, log=print) -> CaseResult:
    """Fly, evaluate from the files, plot and write ``report.md`` for one case (see the module doc).

    Everything is built in a staging folder (:class:`StagedOutput`) and replaces the previous case's
    outputs in ``--out`` only once complete: a re-run leaves exactly its own outputs there (no stale
    runs or plots), an interrupted or failed one leaves ``--out`` as it was."""
    out = Path(options.out)
    if os.path.lexists(out) and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    plan = plan_case(options, out / "runs")  # every input error before any work
    for note in plan.notes:
        log(f"note: {note}", flush=True)
    if options.via == "fly" and not fly_available():
        raise ValueError("--via fly needs the ROS graph (birotor/graph.py), which is not available in this install")
    with StagedOutput(out) as staged:  # --out can be written: a one-line error naming it otherwise
        for left in staged.leftovers():
            kind = "outputs it had moved aside" if left.name.startswith(PREVIOUS_PREFIX) else "its unfinished work"
            log(f"note: {left} is left from a `birotor cases` run that was killed ({kind}); kept, remove it when "
                "done with it", flush=True)
        result = _run_staged(options, _restage(plan, out / "runs", staged.dir / "runs"), out, staged, log)
        replaced = staged.commit()
    if replaced:
        log(f"case {options.case}: replaced the previous " + ", ".join(n + "/" if "." not in n else n for n in replaced)
            + f" in {out}", flush=True)
    log(f"case {options.case} done: {result.report}", flush=True)
    return result


def _restage(plan: Plan, runs_dir: Path, staged_runs: Path) -> Plan:
    """``plan`` with every run file in ``staged_runs`` instead of ``runs_dir`` (same names)."""
    groups = {label: [Episode(e.case, e.index, e.choice, e.start, e.duration,
                              staged_runs / e.path.relative_to(runs_dir), e.seed) for e in eps]
              for label, eps in plan.groups.items()}
    return Plan(groups, dict(plan.choices), list(plan.notes))


def _run_staged(options: CaseOptions, plan: Plan, out: Path, staged: StagedOutput, log) -> CaseResult:
    """The case's work, every file written into ``staged.dir``; the paths it reports (report.md,
    results.json, the returned CaseResult) are the final ones in ``out``."""
    stage = staged.dir
    plots_dir = stage / "plots"
    t0 = time.perf_counter()
    produced = produce(plan, options, log)
    evaluated = evaluate_plan(plan, options, log)
    comparison = None
    if options.via == "fly":
        comparison = compare_with_rollout(plan, options, stage / "rollout_reference", log)
        for row in comparison:
            row["fly"], row["rollout"] = str(staged.final(row["fly"])), str(staged.final(row["rollout"]))
        log(graph_verdict(comparison), flush=True)
    titles = {label: c.title for label, c in plan.choices.items()}
    plots: list[Path] = []
    sections: list[str] = []
    data: dict[str, Any] = {}
    if options.case == 1:
        sections, data, plots = _case1(plan, evaluated, titles, plots_dir, options)
    elif options.case == 2:
        sections, data, plots = _case2(plan, evaluated, titles, plots_dir, options)
    else:
        sections, data, plots = _case3(plan, evaluated, titles, plots_dir, options)
    total = time.perf_counter() - t0
    modes = sorted({r.mode for rs in evaluated.results.values() for r in rs})
    sw = software()
    tables = "\n\n".join(sections)
    final_plots = [staged.final(p) for p in plots]
    report = _report(options, plan, evaluated, produced, comparison, tables, final_plots, out, sw, modes, total)
    (stage / "report.md").write_text(report)
    (stage / "results.json").write_text(json.dumps(json_safe({
        "case": options.case, "command": options.command, "via": options.via, "modes": modes, "software": sw,
        "controllers": {label: {"kind": c.kind, "tail": c.tail, "strategy": c.strategy,
                                "policy": None if c.policy_path is None else str(c.policy_path)}
                        for label, c in plan.choices.items()},
        "runs": {label: [{**r.metrics, "file": str(staged.final(r.path))} for r in rs]
                 for label, rs in evaluated.results.items()},
        "summary": data, "fly_vs_rollout": comparison, "notes": plan.notes,
        "timing": {"produce": produced, "evaluate_wall_s": evaluated.seconds,
                   "evaluate_one_core_s": evaluated.cpu_seconds, "messages": evaluated.messages, "total_s": total},
    }), indent=1))
    log(f"case {options.case}: complete in {total:.1f} s", flush=True)
    runs = [staged.final(e.path) for eps in plan.groups.values() for e in eps]
    return CaseResult(out / "report.md", out / "results.json", final_plots, runs, tables)


def graph_verdict(comparison: list[dict[str, Any]]) -> str:
    """``--via fly``: one sentence on the graph's runs against the in-process ones (report and terminal)."""
    equal = all(r["equal"] for r in comparison)
    worst = max((r["max_abs_state_diff"] for r in comparison), default=0.0)
    return (("The runs through the ROS graph EQUAL the in-process runs: " if equal else
             "The runs through the ROS graph DIFFER from the in-process runs: ")
            + f"{len(comparison)} episode(s) compared state by state, largest |difference| {worst:.3g}")


def _rel(path: Path, base: Path) -> str:
    try:
        return str(path.relative_to(base))
    except ValueError:
        return str(path)


def _plot_single_runs(ev: Evaluated, plots_dir: Path) -> tuple[dict[str, Any], list]:
    """Cases 1 and 3 (one run per controller): each run read back and plotted (runlog.plots.plot_run)."""
    from runlog.plots import plot_run
    from runlog.reader import read_run

    runs, plots = {}, []
    for label, [res] in ev.results.items():
        runs[label] = read_run(res.path)
        plots += plot_run(runs[label], plots_dir)
    return runs, plots


def _case1(plan: Plan, ev: Evaluated, titles: dict[str, str], plots_dir: Path, options: CaseOptions):
    rows, sse_rows, data = [], [], {}
    runs, plots = _plot_single_runs(ev, plots_dir) if options.plots else ({}, [])
    for label, [res] in ev.results.items():
        choice = plan.choices[label]
        m = res.metrics
        vk = vehicle_key(choice.tail)
        thesis = THESIS_CASE1_SETTLING_X.get((choice.kind, vk))
        ours = m["settling_time_x"]
        delta = None if thesis is None or ours is None else ours - thesis
        rows.append([titles[label], f"`{res.path.name}`", fmt(ours), fmt(thesis), fmt(delta),
                     fmt(m["settling_time"]), fmt(m["total_reward"], 1), fmt(m["terminated"])])
        sse = m["steady_state_error"] or {}
        ref = THESIS_TABLE_6_2[vk] if choice.kind == "policy" else {}
        names = ("p_x", "p_y", "theta", "phi")
        sse_rows.append([titles[label], *(
            f"{fmt(sse.get(n))} ({fmt(ref.get(n)) if choice.kind == 'policy' else '-'})"
            if (n != "phi" or choice.tail) else "n/a" for n in names)])
        data[label] = {"settling_time_x": ours, "thesis_settling_time_x": thesis, "settling_time": m["settling_time"],
                       "steady_state_error": sse, "thesis_steady_state_error": ref or None,
                       "total_reward": m["total_reward"], "terminated": m["terminated"]}
    if options.plots and runs:
        plots.append(plot_case1_overlay(runs, titles, plots_dir / "case1_positions.png", CASE1_START[0]))
    sections = [
        "### p_x settling time (2 % of the 2 m step), thesis 6.2\n\n" + md_table(
            ["controller, vehicle", "run file", "ours [s]", "thesis [s]", "ours - thesis [s]",
             "settling ‖p‖/‖p0‖ [s]", "total reward", "left box"], rows),
        "### Steady-state error, mean over the last 0.5 s: ours (thesis Table 6.2; PD: the thesis's runs converge "
        "to 0, not tabulated)\n\n"
        + md_table(["controller, vehicle", "p_x [m]", "p_y [m]", "theta [rad]", "phi [rad]"], sse_rows),
        _answer(plan, data, "settling_time_x", "p_x settling time of the 2 m step",
                "(6.2) PD 1.427 s without tail, 1.545 s with tail; PPO (p2p) with tail 1.465 s; "
                "PPO without tail keeps a steady-state error (Table 6.2)."),
    ]
    return sections, data, plots


def _case2(plan: Plan, ev: Evaluated, titles: dict[str, str], plots_dir: Path, options: CaseOptions):
    dt = SimConfig().dt
    data, rows, plots = {}, [], []
    curves: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {vk: {} for vk in VEHICLES}
    for label, rs in ev.results.items():
        choice = plan.choices[label]
        vk = vehicle_key(choice.tail)
        s = summarize_group(rs)
        thesis = THESIS_TABLE_6_3.get((choice.kind, vk))
        s["thesis_settling_time_mean"] = thesis
        t, m = curve_matrix(rs, dt, options.run_duration)
        curves[vk][label] = (t, m)
        if m.shape[0]:
            s["final_normalized_error_mean"] = float(np.mean(m[:, -1]))
        data[label] = s
        delta = None if thesis is None or s["settling_time_mean"] is None else s["settling_time_mean"] - thesis
        rows.append([titles[label], fmt(s["settling_time_mean"]), fmt(s["settling_time_std"]), fmt(thesis), fmt(delta),
                     f"{s['settled']}/{s['episodes']} ({pct(s['settled_share'])})",
                     f"{s['left_box']}/{s['episodes']} ({pct(s['left_box_share'])})",
                     fmt(s["total_reward_mean"], 1)])
    if options.plots:
        first = next(iter(plan.groups.values()))
        starts = np.array([e.start[:2] for e in first])
        plots.append(plot_case2_starts(starts, plots_dir / "case2_starts.png"))
        for vk, fig in (("no_tail", "6.17"), ("tail", "6.18")):
            if curves[vk]:
                plots.append(plot_case2_curves(
                    curves[vk], titles,
                    f"Case 2, {'with' if vk == 'tail' else 'without'} tail: mean +/- std over episodes (Fig. {fig})",
                    plots_dir / f"case2_normalized_error_{vk}.png"))
    sections = [
        f"### Mean 2 % settling time of |p(t)|/|p(0)| over {options.episodes} seeded random starts "
        f"(seed {options.seed}, p_max = {CASE2_P_MAX:g}), thesis Table 6.3\n\n" + md_table(
            ["controller, vehicle", "mean [s]", "std [s]", "thesis mean [s]", "ours - thesis [s]",
             "settled", "left the box", "mean total reward"], rows)
        + "\n\nThe mean and std are over the episodes that settle; an episode settles when |p(t)|/|p(0)| enters "
          "the 2 % band and stays in it to the end of the run.",
        _answer(plan, data, "settling_time_mean", "mean settling time of |p(t)|/|p(0)|",
                "(Table 6.3) PD 1.61 s both ways; PPO 2.02 s without tail, 1.86 s with tail.",
                per_start={label: [r.metrics["settling_time"] for r in rs] for label, rs in ev.results.items()}),
    ]
    return sections, data, plots


def paired_difference(a: list[float | None], b: list[float | None]) -> tuple[int, int, int, float, float] | None:
    """Settling times of two controllers from the same starts, paired: over the starts both settled
    from, (n, how many b was faster from, how many a was, mean of a - b, its standard error); None
    under two pairs."""
    d = np.array([x - y for x, y in zip(a, b, strict=True) if x is not None and y is not None])
    if d.size < 2:
        return None
    return d.size, int(np.count_nonzero(d > 0)), int(np.count_nonzero(d < 0)), float(d.mean()), \
        float(d.std(ddof=1) / math.sqrt(d.size))


def _paired_text(a: list[float | None], b: list[float | None], first: str, second: str) -> tuple[str, bool]:
    """Words for :func:`paired_difference` (``first`` is a's name), and whether it is a tie: |t| < 2,
    a difference within what the starts' own spread gives by chance."""
    stats = paired_difference(a, b)
    if stats is None:
        return "", False
    n, b_faster, a_faster, mean, se = stats
    t = mean / se if se > 0 else (0.0 if mean == 0 else math.copysign(math.inf, mean))
    tie = abs(t) < 2
    text = (f"; paired over the {n} starts both settled from: {second} faster from {b_faster}, {first} from "
            f"{a_faster}, mean difference {mean:+.3f} ± {se:.3f} s (t = {t:.1f})")
    if tie:
        text += f": **a tie within the noise of {n} starts** (|t| < 2)"
    return text, tie


def _answer(plan: Plan, data: dict[str, dict[str, Any]], key: str, what: str, thesis: str,
            per_start: dict[str, list[float | None]] | None = None) -> str:
    """The user's question, answered from one settling-time entry of the case's table; with
    ``per_start`` (label -> settling time per start, the same starts for every label) each difference
    also paired start by start, and one within the noise called a tie."""
    lines = [f"### Which controller is better, with or without the tail, and by how much ({what})"]
    by = {(c.kind, c.tail): label for label, c in plan.choices.items()}

    def paired(first: tuple[str, bool], second: tuple[str, bool], names: tuple[str, str]) -> tuple[str, bool]:
        if per_start is None or first not in by or second not in by:
            return "", False
        return _paired_text(per_start[by[first]], per_start[by[second]], *names)

    def mean(kind: str, tail: bool) -> float | None:
        label = by.get((kind, tail))
        return None if label is None else data[label][key]

    def share(kind: str, tail: bool) -> str:
        label = by.get((kind, tail))
        if label is None:
            return "-"
        if "settled_share" in data[label]:
            return pct(data[label]["settled_share"])
        return "settles" if data[label][key] is not None else "does not settle"

    for tail in (False, True):
        a, b = mean("pd", tail), mean("policy", tail)
        where = "with tail" if tail else "without tail"
        if a is None or b is None:
            if ("pd", tail) not in by and ("policy", tail) not in by:
                lines.append(f"- {where}: not flown in this invocation.")
            elif ("pd", tail) in by and ("policy", tail) in by:
                lines.append(f"- {where}: PD {share('pd', tail)}, the policy {share('policy', tail)}: "
                             "no settling-time comparison.")
            else:
                lines.append(f"- {where}: only one controller ran, no comparison.")
            continue
        better, worse = ("PD", "the policy") if a <= b else ("the policy", "PD")
        extra, tie = paired(("pd", tail), ("policy", tail), ("PD", "the policy"))
        verdict = f"{better} has the lower mean" if tie else f"{better} settles faster"
        lines.append(
            f"- {where}: {verdict}, {fmt(min(a, b))} s vs {fmt(max(a, b))} s "
            f"({fmt(abs(a - b))} s, {100 * abs(a - b) / max(a, b):.0f} % less time"
            f"{'' if tie else f'; {worse} is slower'}){extra}; "
            f"settled: PD {share('pd', tail)}, policy {share('policy', tail)}."
        )
    titles = {(c.kind, c.tail): c.title for c in plan.choices.values()}
    for kind in CONTROLLER_KINDS:
        a, b = mean(kind, False), mean(kind, True)
        if a is None or b is None:
            continue
        faster = "with the tail" if b < a else "without the tail"
        extra, tie = paired((kind, False), (kind, True), ("without the tail", "with it"))
        lines.append(f"- {titles[(kind, False)]} {fmt(a)} s, {titles[(kind, True)]} {fmt(b)} s: "
                     f"{'lower' if tie else 'faster'} {faster} by {fmt(abs(a - b))} s "
                     f"({100 * abs(a - b) / max(a, b):.0f} %){extra}.")
    lines.append(f"- Thesis: {thesis}")
    return "\n".join(lines)


def _case3(plan: Plan, ev: Evaluated, titles: dict[str, str], plots_dir: Path, options: CaseOptions):
    rows, data = [], {}
    runs, plots = _plot_single_runs(ev, plots_dir) if options.plots else ({}, [])
    for label, [res] in ev.results.items():
        choice = plan.choices[label]
        m = res.metrics
        sse = m["steady_state_error"] or {}
        recipe = policy_recipe(choice.policy_path)
        rows.append([titles[label], recipe or "-", f"`{res.path.name}`", fmt(m["settling_time_x"]),
                     fmt(m["settling_time"]), fmt(_mm(sse.get("p_x")), 2), fmt(_mm(sse.get("p_y")), 2),
                     fmt(sse.get("theta"), 4),
                     fmt(m["total_reward"], 1), fmt(m["terminated"]), THESIS_CASE3[choice.strategy or ""]])
        data[label] = {"strategy": choice.strategy, "title": titles[label], "recipe": recipe, "config": choice.training,
                       "settling_time_x": m["settling_time_x"],
                       "settling_time": m["settling_time"], "steady_state_error": sse,
                       "total_reward": m["total_reward"], "terminated": m["terminated"]}
    if options.plots and runs:
        plots.append(plot_case3(runs, titles, plots_dir / "case3_vanilla_vs_curriculum.png"))
    sections = ["### Vanilla vs curriculum (no tail) from (2, 0), thesis 6.4\n\n" + md_table(
        ["policy", "training", "run file", "settling p_x [s]", "settling ‖p‖/‖p0‖ [s]", "steady p_x [mm]",
         "steady p_y [mm]", "steady theta [rad]", "total reward", "left box", "thesis"], rows), _answer_case3(data)]
    return sections, data, plots


def _mm(metres: float | None) -> float | None:
    return None if metres is None else 1000.0 * metres


def _answer_case3(data: dict[str, dict[str, Any]]) -> str:
    """Curriculum vs each vanilla policy: settling and steady-state position error, one line each."""
    lines = ["### Curriculum or vanilla, and by how much"]
    vanillas = [d for d in data.values() if d["strategy"] == "vanilla"]
    curricula = [d for d in data.values() if d["strategy"] == "curriculum"]
    if not vanillas or not curricula:
        return "\n".join([*lines, "- only one policy ran, no comparison."])

    def offset(d: dict[str, Any]) -> float | None:
        sse = d["steady_state_error"] or {}
        return None if "p_x" not in sse else float(math.hypot(sse["p_x"], sse.get("p_y", 0.0)))

    for d in (*vanillas, *curricula):
        state = "leaves the 10 m box" if d["terminated"] else (
            f"settles (p_x) in {fmt(d['settling_time_x'])} s" if d["settling_time_x"] is not None else "never settles")
        lines.append(f"- {d.get('title', d['strategy'])}: {state}; steady-state position error "
                     f"{fmt(_mm(offset(d)), 2)} mm.")
    paired: list[tuple[str, bool]] = []
    for c in curricula:
        who = "Curriculum" if len(curricula) == 1 else c.get("title", "curriculum")
        for v in vanillas:
            parts = []
            a, b = v["settling_time_x"], c["settling_time_x"]
            if a is not None and b is not None and a != b:
                parts.append(f"settles {'faster' if b < a else 'slower'} by {fmt(abs(a - b))} s")
            elif b is not None and a is None:
                parts.append("settles, where it never does")
            oa, ob = offset(v), offset(c)
            if oa is not None and ob is not None and oa != ob:
                parts.append(f"{'less' if ob < oa else 'more'} steady-state position error "
                             f"({fmt(_mm(ob), 2)} against {fmt(_mm(oa), 2)} mm)")
            faster = b is not None and (a is None or b < a)
            both = faster and oa is not None and ob is not None and ob < oa
            verdict = "beats it on both" if both else "does not beat it on both"
            same = same_recipe(c.get("config") or {}, v.get("config") or {})
            if same:
                paired.append((f"{c.get('title')} / {v.get('title')}", both))
            lines.append(f"- {who} against {v.get('title', 'vanilla')}"
                         f"{' (the same recipe: only the strategy differs)' if same else ''}: "
                         + (", ".join(parts) or "no difference") + f"; {verdict}.")
    if paired:
        wins = [name for name, both in paired if both]
        lines.append(f"- Pairs trained with the same recipe: the curriculum beats vanilla on both in {len(wins)} of "
                     f"{len(paired)}" + (f" ({'; '.join(wins)})" if wins else "") + ".")
    lines.append("- Thesis: curriculum settles in less than 1 s with much less steady-state error than vanilla.")
    return "\n".join(lines)


def _report(options: CaseOptions, plan: Plan, ev: Evaluated, produced: dict[str, Any],
            comparison: list[dict[str, Any]] | None, tables: str, plots: list[Path], out: Path,
            sw: dict[str, str], modes: list[str], total: float) -> str:
    titles = {1: "Case 1: horizontal step from (2, 0)", 2: f"Case 2: {options.episodes} randomly started episodes",
              3: "Case 3: curriculum vs vanilla training"}
    path_text = {"rollout": "in process (controller_nodes.runner + runlog.rollout.write_trajectory), no ROS graph",
                 "ros_graph": "the ROS 2 graph of `birotor fly` (sim node, controller node, command mux, recorder)"}
    lines = [
        f"# {titles[options.case]}",
        "",
        f"- command: `{options.command}`",
        f"- software: birotor {sw['version']}, git commit {sw['commit']}",
        f"- runs produced by: {'; '.join(path_text.get(m, m) for m in modes)} (the `mode` recorded in the files)",
        f"- {sum(len(v) for v in ev.results.values())} run file(s) in `{_rel(out / 'runs', out)}/`; every number "
        "below was computed from the run files alone (runlog.reader.read_run + runlog.metrics.evaluate)",
        "- controllers: " + "; ".join(
            f"{c.title} = " + ("shipped PD gains" if c.policy_path is None else f"`{c.policy_path.name}`")
            for c in plan.choices.values()),
        f"- timing: flying + writing {produced['seconds']:.1f} s wall"
        + (f" ({produced['cpu_seconds']:.1f} CPU-s in the flying processes)" if options.via == "rollout" else
           " (ROS graph: process start-up and DDS matching included)")
        + f"; evaluating {ev.seconds:.1f} s wall, "
        + ", ".join(f"{label} {ev.cpu_seconds[label]:.2f} s on one core "
                    f"({ev.messages[label] / ev.cpu_seconds[label]:,.0f} messages/s)"
                    for label in ev.results if ev.cpu_seconds[label] > 0)
        + f"; whole case {total:.1f} s (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)",
    ]
    if plan.notes:
        lines += ["", "Notes:", *(f"- {n}" for n in plan.notes)]
    lines += ["", "## Results beside the thesis", "", tables]
    if comparison is not None:
        lines += ["", "## ROS graph vs in process", "",
                  graph_verdict(comparison) + "; in-process copies in `rollout_reference/`.", ""]
        lines.append(md_table(["run", "states (graph / in process)", "max abs state diff", "metrics differing"],
                              [[f"`{Path(r['fly']).name}`", f"{r['states_fly']} / {r['states_rollout']}",
                                f"{r['max_abs_state_diff']:.3g}", ", ".join(r["metrics_differing"]) or "none"]
                               for r in comparison]))
    if plots:
        lines += ["", "## Figures", ""]
        lines += [f"![{p.stem}]({_rel(p, out)})" for p in plots]
    lines += ["", "Definitions: settling time = 2 % settling (SPEC section 5; runlog.metrics); steady-state error = "
              "mean of the error state over the last 0.5 s; 'left box' = |p|_inf > 5 m (4.20).", ""]
    return "\n".join(lines)
