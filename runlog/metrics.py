"""Offline metrics of a run (INTERFACES.md ``birotor eval --json``; thesis ch. 6).

Pure functions on arrays (the PD tuner and ``birotor cases`` use them on in-process
trajectories) and :func:`evaluate` on a :class:`~runlog.reader.Run` read from a file.

Definitions (SPEC.md section 5):

* **settling time** of a signal within a band: the time, from the first sample, of the
  first sample after which ``|signal|`` stays ``<= band`` until the end; ``None`` if the last
  sample is outside the band (it never settles within the run);
* ``settling_time_x``: band 2 % of the initial offset ``|p_x(0) - g_x|`` on ``p_x - g_x``
  (thesis Case 1); ``None`` if the initial offset is 0;
* ``settling_time``: band 0.02 on the normalized position error
  ``|p(t) - g| / |p(0) - g|`` (Euclidean; thesis Case 2); ``None`` if ``p(0) = g``;
* ``steady_state_error``: per state name, the mean of the error state over the last 0.5 s;
* ``total_reward``: Eq. 4.21/4.22 summed over steps; step k's reward uses the error state at
  ``t_k`` and the command the simulator applied in the step ``t_{k-1} -> t_k``: the latest
  command logged before ``t_k`` (zero-order hold, as the simulator does), clipped to the
  actuator range as the simulator clips it, normalized with ``normalized_action``;
* ``terminated``: some state left the 10 m box around the goal (4.20).

A run file may lack states (a recovered file whose damaged chunks were cut out, a recording that
began after the run): the figures then count from the run's start, sim time 0, and its start
state from the run record (when the first state recorded is later than that), and a settling
time that fell where no state was recorded (the band entered within a hole, or before the first
state recorded) is ``None`` with a problem line saying where, not the first state after it. A run
that left the box, or shorter than the 0.5 s window, has no steady state (``None``, said why); a
run none of whose steps had a command has no ``total_reward`` (``None``).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import PurePath
from typing import TYPE_CHECKING, Any

import numpy as np

from runlog.metadata import controller_type, start_state_of
from sim_node.params import SimConfig, VehicleParams, is_number
from sim_node.task import normalized_action, out_of_box, reward

if TYPE_CHECKING:
    from runlog.reader import Run

GAP_STEPS = 1.5  # steps between neighbouring messages beyond which some are missing (here and in runlog.reader)
SETTLING_FRACTION = 0.02
STEADY_STATE_WINDOW = 0.5  # s
NOTHING_TO_EVALUATE = "no state samples: nothing to evaluate"


def settling_time(times: np.ndarray, signal: np.ndarray, band: float) -> float | None:
    """Time (from ``times[0]``) after which ``|signal| <= band`` holds to the end; ``None`` if never."""
    t = np.asarray(times, dtype=float)
    s = np.abs(np.asarray(signal, dtype=float))
    if t.shape != s.shape or t.ndim != 1:
        raise ValueError(f"times and signal must be 1-D of equal length, got {t.shape} and {s.shape}")
    if not band > 0:
        raise ValueError(f"band must be > 0, got {band!r}")
    if t.size == 0:
        return None
    return settling_in_record(t, s, band, float(t[0]), np.inf)[0]  # (every sample there, from the first)


def settling_time_x(
    times: np.ndarray, p_x: np.ndarray, goal_x: float = 0.0, fraction: float = SETTLING_FRACTION
) -> float | None:
    """2 % settling time of ``p_x`` relative to its initial offset from the goal (thesis Case 1)."""
    e = np.asarray(p_x, dtype=float) - goal_x
    if e.size == 0 or e[0] == 0.0:
        return None
    return settling_time(times, e, fraction * abs(float(e[0])))


def normalized_position_error(positions: np.ndarray, goal: Sequence[float] = (0.0, 0.0),
                              start: Sequence[float] | np.ndarray | None = None) -> np.ndarray | None:
    """``|p(t) - g| / |p(0) - g|`` for positions (N, 2), ``p(0)`` the first position or ``start``
    ([p_x, p_y, ...]: a run whose first state was not recorded, :func:`evaluate`); ``None`` if the
    run starts at the goal."""
    p = np.asarray(positions, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] == 0:
        raise ValueError(f"positions must have shape (N, 2), got {p.shape}")
    g = np.asarray(goal, dtype=float)
    d = np.linalg.norm(p - g, axis=1)
    d0 = d[0] if start is None else float(np.linalg.norm(np.asarray(start[:2], dtype=float) - g))
    if d0 == 0.0:
        return None
    return d / d0


def settling_time_normalized(
    times: np.ndarray, positions: np.ndarray, goal: Sequence[float] = (0.0, 0.0), fraction: float = SETTLING_FRACTION
) -> float | None:
    """2 % settling time of the normalized position error (thesis Case 2)."""
    if len(positions) == 0:
        return None
    e = normalized_position_error(positions, goal)
    if e is None:
        return None
    return settling_time(times, e, fraction)


def steady_state_error(
    times: np.ndarray, errors: np.ndarray, names: Sequence[str], window: float = STEADY_STATE_WINDOW
) -> dict[str, float] | None:
    """Mean of each error-state component over the last ``window`` seconds (``None`` if no samples)."""
    t = np.asarray(times, dtype=float)
    e = np.asarray(errors, dtype=float)
    if t.size == 0:
        return None
    if e.shape != (t.size, len(names)):
        raise ValueError(f"errors must have shape ({t.size}, {len(names)}), got {e.shape}")
    mask = t >= t[-1] - window - 1e-9
    mean = e[mask].mean(axis=0)
    return {name: float(v) for name, v in zip(names, mean, strict=True)}


def settling_in_record(
    times: np.ndarray, signal: np.ndarray, band: float, origin: float, max_step: float
) -> tuple[float | None, str | None]:
    """:func:`settling_time` of recorded samples that may have holes and may begin after the run's
    start ``origin``: the time from ``origin`` of the first sample after which ``|signal| <= band``
    holds, and ``None`` if never; also ``None``, with the span in words, when the sample before that
    one (or ``origin``) lies more than ``max_step`` before it: the band was entered unseen."""
    t = np.asarray(times, dtype=float)
    s = np.abs(np.asarray(signal, dtype=float))
    if t.size == 0:
        return None, None
    outside = np.flatnonzero(~(s <= band))  # NaN counts as outside
    if outside.size and outside[-1] == t.size - 1:
        return None, None
    k = int(outside[-1]) + 1 if outside.size else 0
    before = float(t[k - 1]) if k > 0 else origin
    if t[k] - before > max_step:
        return None, f"entered its band between {before:.2f} s and {t[k]:.2f} s, where no state was recorded"
    return float(t[k] - origin), None


def error_states(states: np.ndarray, goal: Sequence[float]) -> np.ndarray:
    e = np.array(states, dtype=float, copy=True)
    if e.size:
        e[:, 0] -= goal[0]
        e[:, 1] -= goal[1]
    return e


def applied_commands(
    vehicle: VehicleParams,
    state_t_ns: np.ndarray,
    cmd_t_ns: np.ndarray,
    cmd_thrust: np.ndarray,
    tail_t_ns: np.ndarray | None = None,
    cmd_tail: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The SI command applied in each step ``t_{k-1} -> t_k`` (k >= 1), and which steps had one.

    Zero-order hold of the latest command logged strictly before ``t_k``, clipped to the
    actuator range. A tailed vehicle without any tail command gets tau_tail = 0.
    """
    st = np.asarray(state_t_ns, dtype=np.int64)[1:]
    n = st.size
    out = np.zeros((n, vehicle.command_dim))
    have = np.zeros(n, dtype=bool)
    ct = np.asarray(cmd_t_ns, dtype=np.int64)
    if ct.size:
        idx = np.searchsorted(ct, st, side="left") - 1
        have = idx >= 0
        out[have, :2] = np.clip(np.asarray(cmd_thrust, dtype=float)[idx[have]], 0.0, vehicle.f_max)
    if vehicle.tail and tail_t_ns is not None and cmd_tail is not None and len(tail_t_ns):
        tt = np.asarray(tail_t_ns, dtype=np.int64)
        j = np.searchsorted(tt, st, side="left") - 1
        ok = j >= 0
        tau = np.asarray(cmd_tail, dtype=float)
        out[ok, 2] = np.clip(tau[j[ok]], -vehicle.tail_torque_max, vehicle.tail_torque_max)
    return out, have


def step_rewards(vehicle: VehicleParams, errors: np.ndarray, commands: np.ndarray) -> np.ndarray:
    """Eq. 4.21/4.22 for steps k >= 1: ``errors`` rows 1..N with the SI commands of those steps."""
    return reward(errors, normalized_action(commands, vehicle), vehicle)


def controller_name(desc: Any) -> str:
    """A controller description in a few words: ``pd`` (the shipped gains), ``pd (own gains)``,
    ``policy vanilla_no_tail``, ``unknown``."""
    kind = controller_type(desc)
    if kind is None:  # no controller description: runlog.reader reports the bad value
        return "unknown"
    if kind == "pd" and isinstance(desc.get("gains"), dict) and not _shipped_pd_gains(desc["gains"]):
        return "pd (own gains)"  # (a tuned or hand-edited file: told apart from the shipped PD in a table)
    if kind == "policy" and desc.get("file"):
        stem = str(desc["file"]).rsplit(".", 1)[0]
        folder = PurePath(str(desc.get("path") or "")).parent.name
        if stem == "policy" and folder:  # what birotor train writes: name it by its run folder
            stem = f"{folder}/{stem}"
        return f"policy {stem}"
    return kind


def _shipped_pd_gains(gains: dict[str, Any]) -> bool:
    """Whether ``gains`` (a run record's) are the project's shipped PD gains of either vehicle; a record
    that does not give every gain is not judged (True)."""
    shipped = _shipped_gains_records()
    return not set(shipped[0]) <= set(gains) or any(gains == s for s in shipped)


@functools.cache
def _shipped_gains_records() -> tuple[dict[str, Any], ...]:
    """The shipped gains of both vehicles as run records hold them (read once: ``controller_name``
    runs per run, 400 times in a Case 2)."""
    from dataclasses import asdict

    from controller_nodes.pd import PDGains

    return tuple(asdict(PDGains.default(tail)) for tail in (False, True))


def _policy_of(desc: Any) -> dict[str, Any] | None:
    """A policy controller's file, path and sha256 (which weights flew), None for another."""
    if not isinstance(desc, dict) or desc.get("type") != "policy":
        return None
    return {k: desc.get(k) for k in ("file", "path", "sha256")}


def controller_label(metadata: dict[str, Any]) -> str:
    """Which controller flew, for people: ``pd``, ``policy vanilla_no_tail``, or with a live swap
    ``pd, then policy p2p_no_tail from 1 s``, ``pd, then pd with other gains from 2 s`` (the run
    metadata's ``controller`` and ``swap``)."""
    label = controller_name(metadata.get("controller"))
    swap = metadata.get("swap")
    if isinstance(swap, dict):
        at = swap_time(metadata)
        when = f" from {at:g} s" if at is not None else ""
        to = swap.get("controller")
        first = metadata.get("controller")
        other = controller_name(to)
        if controller_type(to) == "pd" == controller_type(first) and isinstance(to, dict) \
                and isinstance(first, dict) and to.get("gains") != first.get("gains"):
            other = "pd with other gains"  # (PD to PD: what tells the two apart)
        label += f", then {other}{when}"
    return label


def swap_time(metadata: dict[str, Any]) -> float | None:
    """The run record's swap time (``swap.at``, sim s), None without a usable one (the reader reports it)."""
    swap = metadata.get("swap")
    at = swap.get("at") if isinstance(swap, dict) else None
    return float(at) if is_number(at) and at >= 0 else None


def _swap_summary(swap: Any) -> dict[str, Any] | None:
    if not isinstance(swap, dict):
        return None
    desc = swap.get("controller")
    return {"at": swap.get("at"), "to": swap.get("to"),
            "controller": controller_type(desc), "policy": _policy_of(desc)}


# INTERFACES.md's keys of `birotor eval --json` (its "at least"): an input that cannot be read has them too, null.
CONTRACT_KEYS = ("settling_time_x", "settling_time", "steady_state_error", "total_reward", "terminated", "duration")


def unreadable(path: str, error: str) -> dict[str, Any]:
    """The ``birotor eval --json`` object of an input that could not be read: ``file``, ``error`` and
    INTERFACES.md's keys, null (one object per input, and the same keys in each)."""
    return {"file": path, "error": error, **dict.fromkeys(CONTRACT_KEYS)}


def evaluated(result: dict[str, Any]) -> bool:
    """Whether :func:`evaluate` had states to evaluate (``birotor eval`` fails a run without: a header-only
    or foreign file, one cut before its first chunk, or one whose every state was unusable)."""
    return result.get("start") is not None


def evaluate(run: Run) -> dict[str, Any]:
    """The ``birotor eval --json`` object of one run (see the module docstring)."""
    problems = list(run.problems)
    vehicle = run.vehicle
    goal = run.goal
    out: dict[str, Any] = {
        "file": str(run.path),
        "controller": run.controller,
        "controller_detail": controller_label(run.metadata),
        "policy": _policy_of(run.metadata.get("controller")),
        "swap": _swap_summary(run.metadata.get("swap")),
        "vehicle": None if vehicle is None else ("tail" if vehicle.tail else "no_tail"),
        "partial": run.partial,
        "settling_time_x": None,
        "settling_time": None,
        "steady_state_error": None,
        "total_reward": None,
        "terminated": None,
        "duration": 0.0,
        "steps": 0,
        "goal": list(goal),
        "start": None,
        "messages": run.messages_read,
        "problems": problems,
    }
    if vehicle is None or len(run.state) == 0:
        problems.append(NOTHING_TO_EVALUATE)
        return out
    t = run.state.t
    states = run.state.values
    errors = error_states(states, goal)
    dt = run.dt if run.dt is not None else (median_step(run.state.t_ns) or SimConfig().dt)
    origin, start = _run_start(run, dt, problems)
    out["duration"] = float(t[-1] - origin)
    out["steps"] = int(len(t) - 1)
    out["start"] = [float(v) for v in start]
    # Bands relative to a zero offset are empty: say why the figures are null, not "never settles".
    offset_x = float(start[0] - goal[0])
    if offset_x == 0.0:
        problems.append("p_x starts at the goal: settling_time_x is undefined (a band of 2 % of 0 m)")
    else:
        out["settling_time_x"], unseen = settling_in_record(
            t, errors[:, 0], SETTLING_FRACTION * abs(offset_x), origin, GAP_STEPS * dt)
        if unseen:
            problems.append(f"settling_time_x is unknown: p_x {unseen}")
    normalized = normalized_position_error(states[:, :2], goal, start)
    if normalized is None:
        problems.append("the start is the goal: settling_time is undefined (|p(0) - g| = 0)")
    else:
        out["settling_time"], unseen = settling_in_record(t, normalized, SETTLING_FRACTION, origin, GAP_STEPS * dt)
        if unseen:
            problems.append(f"settling_time is unknown: |p - g| / |p(0) - g| {unseen}")
    out["terminated"] = bool(np.any(out_of_box(errors)))
    if out["terminated"]:
        problems.append("the vehicle left the box: no steady state")
    elif t[-1] - origin < STEADY_STATE_WINDOW - 1e-9:
        problems.append(f"the run lasted {t[-1] - origin:.2f} s, less than the {STEADY_STATE_WINDOW:g} s window of "
                        "the steady state: none given")
    else:
        out["steady_state_error"] = steady_state_error(t, errors, vehicle.state_names)
    if len(run.cmd_thrust) == 0:
        problems.append("no thrust commands: total_reward not computed")
    elif len(t) > 1:
        commands, have = applied_commands(
            vehicle, run.state.t_ns, run.cmd_thrust.t_ns, run.cmd_thrust.values, run.cmd_tail.t_ns, run.cmd_tail.values
        )
        if vehicle.tail and len(run.cmd_tail) == 0:
            problems.append("no tail torque commands: tau_tail taken as 0 in total_reward")
        missing = int(np.count_nonzero(~have))
        if missing:
            problems.append(f"{missing} step(s) before the first command left out of total_reward")
        # A step whose state before it was not recorded (a hole) has no known command: the one logged
        # before it is from before the hole.
        after_hole = np.diff(t) > GAP_STEPS * dt
        if np.any(after_hole & have):
            problems.append(f"{int(np.count_nonzero(after_hole & have))} step(s) after a hole in the states left out "
                            "of total_reward")
        if origin < t[0] or np.any(after_hole):
            problems.append(f"total_reward sums the {int(np.count_nonzero(have & ~after_hole))} step(s) recorded, not "
                            "the whole run's")
        have &= ~after_hole
        if np.any(have):
            rewards = step_rewards(vehicle, errors[1:][have], commands[have])
            out["total_reward"] = float(np.sum(rewards))
    return out


def median_step(t_ns: np.ndarray) -> float | None:
    """The median positive step (s) between stamps (ns), None without one: a run's control step when
    its record does not say (every state is one step; runlog.reader's checks, and :func:`evaluate`)."""
    steps = np.diff(np.asarray(t_ns, dtype=np.int64))
    steps = steps[steps > 0]
    return float(np.median(steps)) / 1e9 if steps.size else None


def _run_start(run: Run, dt: float, problems: list[str]) -> tuple[float, np.ndarray]:
    """The run's start (sim time, s) and start state: the first state recorded, unless it is stamped
    later than the run's start, sim time 0 (lost with a damaged chunk, or a recording begun late),
    and the run record holds the start state; then 0 and that one."""
    t0, first = float(run.state.t[0]), run.state.values[0]
    if t0 <= 0.5 * dt:
        return t0, first
    start = start_state_of(run.metadata, first.shape[0])
    if start is not None:
        problems.append(f"the first state recorded is at {t0:.2f} s: the figures count from the run's start at 0 s, "
                        "from the run record's start state")
        return 0.0, np.asarray(start, dtype=float)
    problems.append(f"the first state recorded is at {t0:.2f} s, after the run's start, and the run record has no "
                    "usable start state: the figures count from that state")
    return t0, first
