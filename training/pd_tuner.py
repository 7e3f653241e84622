"""PD gain tuning: Particle Swarm Optimization, then Nelder-Mead (thesis ch. 6.1, SPEC section 3).

The objective is the thesis's: the total reward (4.21/4.22, as scored by
:func:`controller_nodes.runner.run`) summed over a fixed set of random starts drawn from
``InitialStateDistribution.vanilla(3.0)`` (thesis 6.1, Fig. 6.1: 20 starts, 4 s each).
An episode that leaves the 10 m box stops collecting reward there (the thesis's
termination, 4.20), as the runner does.

Search space. The Table 6.1 gains (:func:`controller_nodes.pd.tunable_names`) and, by
default, the tilt clip ``theta_max`` too: the thesis does not give its value, so it is a
design choice like the gains, and it bounds how hard the outer loop may accelerate
sideways. Its upper bound 0.75 rad keeps 1.5 cos(theta_max) > 1.09 of the weight
available vertically at full tilt (thrust-to-weight 1.5), i.e. altitude stays
controllable at the clip. ``--no-theta-max`` keeps it fixed. The swarm searches the box
normalized to [0, 1]^n so that every gain moves on the same scale.

Corner guard. Twenty random starts rarely come close to the corners (+-p_max, +-p_max)
of the start box, and gains tuned without them flew home from everywhere but there (the
first tuning run's gains flipped over from (3, 3): both rotors saturated). So, by
default, each candidate also flies from the four corners, and every corner it does not
return from (left the box, or |p| > 0.1 m at the end) costs more than the whole reward
range: a constraint, not a trade-off. Their reward is not counted (the objective stays
the thesis's 20-start total). ``corner_check=False`` (``--no-corners``) drops it.

Settling tie-break. The thesis reports the p_x settling time from (2, 0) (Case 1). The
reward does not see settling time directly, so ``settling_target`` / ``settling_penalty``
optionally subtract ``penalty * max(0, t_s - target)`` (reward per second late) from the
objective: a soft constraint that matters only when the reward-optimal gains settle late.

Plain numpy/scipy: no ROS. Evaluations fan out over at most ``workers`` processes
(:mod:`multiprocessing`); each rollout is deterministic, so the result does not depend on
the number of workers.
"""

from __future__ import annotations

import math
import multiprocessing
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any, TextIO

import numpy as np
from scipy.optimize import minimize

from controller_nodes.pd import PDController, PDGains, tunable_names
from controller_nodes.runner import run
from runlog.metrics import SETTLING_FRACTION
from runlog.metrics import settling_time as metrics_settling_time
from sim_node.params import SimConfig, VehicleParams, makes_no_step
from sim_node.task import InitialStateDistribution

# Search box per tunable, in the gain's own units. Wide around Table 6.1 (a few times
# each value); the tail-coupling gains may take either sign (the thesis's K_pphi is < 0).
BOUNDS: dict[str, tuple[float, float]] = {
    "k_px": (0.2, 12.0),
    "k_dx": (0.2, 12.0),
    "k_py": (0.2, 20.0),
    "k_dy": (0.2, 12.0),
    "k_ptheta": (0.5, 40.0),
    "k_dtheta": (0.05, 10.0),
    "k_ptheta_tail": (-10.0, 10.0),
    "k_dtheta_tail": (-5.0, 5.0),
    "k_pphi": (-10.0, 10.0),
    "k_dphi": (-5.0, 5.0),
    "theta_max": (0.2, 0.75),
}

CASE1_START = (2.0, 0.0)  # thesis Case 1: the horizontal step whose p_x settling time ch. 6.2.1 reports
CASE1_DURATION = 4.0  # s, for the Case-1 and corner checks, whatever the tuning episodes' length
BAD_REWARD = -1e9  # a non-finite score (should not happen: commands are validated) ranks last
CORNER_TOLERANCE = 0.1  # m: |p| at the end of a corner episode above this counts as not returning
# Per failed corner: more than the best attainable total (20 starts x 400 steps x 25 = 2e5).
CORNER_PENALTY = 1e6
# Budget bounds, refused up front rather than met as a MemoryError deep in the search. A tuning
# episode holds its whole trajectory in memory (controller_nodes.runner.run preallocates it): an
# hour of sim time is 360,000 steps, tens of MB, as `birotor rollout` holds at most. Every particle
# flies every start (and the 4 corners) in each iteration, and one iteration's episodes are listed
# at once: a few thousand particles x a few hundred starts keeps that list to a few hundred MB
# (the thesis: tens of particles, 20 starts).
MAX_DURATION = 3600.0  # s per tuning episode
MAX_PARTICLES = 2000
MAX_STARTS = 200


def settling_time(
    times: np.ndarray, values: np.ndarray, initial: float, fraction: float = SETTLING_FRACTION
) -> float | None:
    """The 2 % settling time: the first time after which ``|values|`` stays within ``fraction * |initial|``.

    ``None`` if the last sample is still outside the band (it never settles in the run).
    The evaluator's definition (:func:`runlog.metrics.settling_time`), so tuner and
    ``birotor eval`` agree by construction.
    """
    return metrics_settling_time(times, values, fraction * abs(initial))


@dataclass(frozen=True)
class TunerConfig:
    """Budget and problem of one tuning run (validated)."""

    tail: bool = False
    seed: int = 0
    particles: int = 24
    iterations: int = 40
    nm_evals: int = 400
    starts: int = 20
    duration: float = 4.0
    p_max: float = 3.0
    workers: int = 1
    tune_theta_max: bool = True
    corner_check: bool = True
    settling_target: float = 0.0  # s; 0 = no settling tie-break
    settling_penalty: float = 0.0  # reward per second of Case-1 settling time beyond the target
    inertia: float = 0.7298  # PSO constriction coefficients (Clerc & Kennedy 2002)
    cognitive: float = 1.49618
    social: float = 1.49618

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        for name in ("particles", "iterations", "starts", "workers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.particles < 2:
            raise ValueError(f"particles must be >= 2 (a swarm), got {self.particles}")
        if self.particles > MAX_PARTICLES:
            raise ValueError(f"particles must be at most {MAX_PARTICLES} (each flies every start in every iteration, "
                             f"and an iteration's episodes are held in memory at once), got {self.particles}")
        if self.starts > MAX_STARTS:
            raise ValueError(f"starts must be at most {MAX_STARTS} (every particle flies each of them in every "
                             f"iteration, and an iteration's episodes are held in memory at once), got {self.starts}")
        if isinstance(self.nm_evals, bool) or not isinstance(self.nm_evals, int) or self.nm_evals < 0:
            raise ValueError(f"nm_evals must be an integer >= 0, got {self.nm_evals!r}")
        if self.workers > 2:
            raise ValueError(f"workers must be 1 or 2 (the machine's 2 cores are shared), got {self.workers}")
        for name in ("duration", "p_max", "settling_target", "settling_penalty", "inertia", "cognitive", "social"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.duration <= 0:
            raise ValueError(f"duration must be > 0 s, got {self.duration}")
        dt = SimConfig().dt
        # makes no control step (as runner.run counts them): every episode would score 0
        if makes_no_step(self.duration, dt):
            raise ValueError(f"duration {self.duration:g} s is shorter than one control step ({dt:g} s)")
        if self.duration > MAX_DURATION:
            raise ValueError(f"duration must be at most {MAX_DURATION:g} s (an episode's trajectory is held in "
                             f"memory, as `birotor rollout` holds at most), got {self.duration:g}")
        if self.settling_target > 0 and not self.settling_aware:
            raise ValueError(f"settling_target {self.settling_target:g} s has no effect without settling_penalty > 0 "
                             "(the tie-break subtracts penalty x seconds late); give both, or neither")
        InitialStateDistribution.vanilla(self.p_max)  # validates p_max against the box

    @property
    def names(self) -> tuple[str, ...]:
        return tunable_names(self.tail) + (("theta_max",) if self.tune_theta_max else ())

    @property
    def settling_aware(self) -> bool:
        return self.settling_penalty > 0


# --- one evaluation -------------------------------------------------------------------
def _rollout(task: tuple[bool, dict[str, Any], tuple[float, ...], float, str]) -> float:
    """Worker: one episode scored by ``kind``: "reward" its total reward; "settle" its p_x
    settling time (inf if never); "corner" 1.0 if it does not come home, else 0.0."""
    tail, gains, start, duration, kind = task
    vehicle = VehicleParams.for_tail(tail)
    traj = run(PDController(vehicle, PDGains(**gains)), np.array(start), duration)
    if kind == "settle":
        if traj.terminated:
            return math.inf
        ts = settling_time(traj.times, traj.errors[:, 0], start[0])
        return math.inf if ts is None else ts
    if kind == "corner":
        home = not traj.terminated and float(np.hypot(*traj.errors[-1, :2])) <= CORNER_TOLERANCE
        return 0.0 if home else 1.0
    total = float(traj.rewards.sum())
    return total if math.isfinite(total) else BAD_REWARD


def case1_settling_time(gains: PDGains, tail: bool, duration: float = CASE1_DURATION) -> float | None:
    """p_x 2 % settling time of the PD from (2, 0) (thesis Case 1); None if it never settles."""
    start = np.zeros(VehicleParams.for_tail(tail).state_dim)
    start[:2] = CASE1_START
    ts = _rollout((tail, asdict(gains), tuple(start), duration, "settle"))
    return None if math.isinf(ts) else ts


@dataclass
class Evaluation:
    """Scores of one candidate: total reward over the starts, Case-1 settling time, objective."""

    reward: float
    settling: float  # s, inf if it never settles; nan when not computed
    objective: float
    corners_failed: int = 0


class Objective:
    """The tuning objective over a fixed, seeded set of starts; evaluates batches of candidates."""

    def __init__(self, config: TunerConfig, base: PDGains, pool_map: Callable[..., Any] = map) -> None:
        self.config = config
        self.base = base
        self.vehicle = VehicleParams.for_tail(config.tail)
        rng = np.random.default_rng(config.seed)
        dist = InitialStateDistribution.vanilla(config.p_max)
        self.starts = [dist.sample(rng, self.vehicle) for _ in range(config.starts)]
        self.lower = np.array([BOUNDS[n][0] for n in config.names])
        self.upper = np.array([BOUNDS[n][1] for n in config.names])
        self._map = pool_map
        self.evaluations = 0

    # normalized [0, 1]^n <-> gains
    def to_unit(self, gains: PDGains) -> np.ndarray:
        x = np.array([getattr(gains, n) for n in self.config.names], dtype=float)
        return np.clip((x - self.lower) / (self.upper - self.lower), 0.0, 1.0)

    def to_gains(self, unit: np.ndarray) -> PDGains:
        x = self.lower + np.clip(unit, 0.0, 1.0) * (self.upper - self.lower)
        values = {n: float(v) for n, v in zip(self.config.names, x, strict=True)}
        return replace(self.base, **values)  # type: ignore[arg-type]  # float fields by name

    @property
    def corners(self) -> list[np.ndarray]:
        """The four corners (+-p_max, +-p_max) of the start box (empty without the corner guard)."""
        if not self.config.corner_check:
            return []
        out = []
        for sx in (1.0, -1.0):
            for sy in (1.0, -1.0):
                s = np.zeros(self.vehicle.state_dim)
                s[:2] = sx * self.config.p_max, sy * self.config.p_max
                out.append(s)
        return out

    def evaluate(self, gains_list: Sequence[PDGains]) -> list[Evaluation]:
        c = self.config
        settle_start = np.zeros(self.vehicle.state_dim)
        settle_start[:2] = CASE1_START
        corners = self.corners
        n_s, n_c = len(self.starts), len(corners)
        tasks = []
        for g in gains_list:
            d = asdict(g)
            tasks += [(c.tail, d, tuple(s), c.duration, "reward") for s in self.starts]
            tasks += [(c.tail, d, tuple(s), CASE1_DURATION, "corner") for s in corners]
            if c.settling_aware:
                tasks.append((c.tail, d, tuple(settle_start), CASE1_DURATION, "settle"))
        per = n_s + n_c + (1 if c.settling_aware else 0)
        values = list(self._map(_rollout, tasks))
        out = []
        for i in range(len(gains_list)):
            chunk = values[i * per : (i + 1) * per]
            total = float(sum(chunk[:n_s]))
            failed = int(sum(chunk[n_s : n_s + n_c]))
            settle = chunk[-1] if c.settling_aware else math.nan
            objective = total - CORNER_PENALTY * failed
            if c.settling_aware:
                late = CASE1_DURATION if math.isinf(settle) else max(0.0, settle - c.settling_target)
                objective -= c.settling_penalty * late
            out.append(Evaluation(total, settle, objective, failed))
        self.evaluations += len(gains_list)
        return out


# --- the optimizers -------------------------------------------------------------------
def pso(
    score: Callable[[np.ndarray], np.ndarray],
    dim: int,
    particles: int,
    iterations: int,
    rng: np.random.Generator,
    seeds: np.ndarray | None = None,
    inertia: float = 0.7298,
    cognitive: float = 1.49618,
    social: float = 1.49618,
    report: Callable[[int, float], None] | None = None,
) -> tuple[np.ndarray, float, list[float]]:
    """Global-best PSO *maximizing* ``score`` over the unit box [0, 1]^dim.

    ``score`` takes an (n, dim) array and returns n values. Standard form:
    v <- w v + c1 r1 (p_best - x) + c2 r2 (g_best - x); x <- clip(x + v). Rows of
    ``seeds`` replace the first random particles (the starting gains), so the result is
    never worse than them. Velocities are clamped to half the box per step, and zeroed
    in a coordinate that hits a wall (so particles do not stick there).
    Returns (best position, best score, best score after each iteration).
    """
    x = rng.uniform(0.0, 1.0, size=(particles, dim))
    if seeds is not None and len(seeds):
        x[: len(seeds)] = np.clip(seeds[:particles], 0.0, 1.0)
    v = rng.uniform(-0.1, 0.1, size=(particles, dim))
    p_best, p_score = x.copy(), np.asarray(score(x), dtype=float)
    g = int(np.argmax(p_score))
    history = [float(p_score[g])]
    if report:
        report(0, history[-1])
    for it in range(1, iterations + 1):
        r1, r2 = rng.uniform(size=(2, particles, dim))
        v = inertia * v + cognitive * r1 * (p_best - x) + social * r2 * (p_best[g] - x)
        v = np.clip(v, -0.5, 0.5)
        x = x + v
        hit = (x < 0.0) | (x > 1.0)
        x = np.clip(x, 0.0, 1.0)
        v[hit] = 0.0
        s = np.asarray(score(x), dtype=float)
        better = s > p_score
        p_best[better], p_score[better] = x[better], s[better]
        g = int(np.argmax(p_score))
        history.append(float(p_score[g]))
        if report:
            report(it, history[-1])
    return p_best[g].copy(), float(p_score[g]), history


@dataclass
class TuneResult:
    """What ``tune`` found, with the starting point's scores for comparison."""

    gains: PDGains
    reward: float
    objective: float
    settling: float | None
    start_gains: PDGains
    start_reward: float
    start_settling: float | None
    corners_failed: int = 0
    start_corners_failed: int = 0
    pso_history: list[float] = field(default_factory=list)
    evaluations: int = 0


def tune(config: TunerConfig, start: PDGains | None = None, out: TextIO | None = None) -> TuneResult:
    """PSO over the bounded gains, then Nelder-Mead from the swarm's best; maximizes the objective.

    Progress goes to ``out`` (default: standard output at call time). Interrupted (Ctrl-C) after
    the starting gains were scored, it prints the best gains evaluated so far there, marked as
    interrupted, and raises KeyboardInterrupt again. ValueError if ``start`` uses the printed
    (wrong-signed) Eq. 3.18: the tuner tunes the corrected law.
    """
    out = out if out is not None else sys.stdout
    start = start if start is not None else PDGains.thesis(config.tail)
    if start.printed_eq_3_18:
        raise ValueError("starting gains have printed_eq_3_18: true (the thesis's misprinted Eq. 3.18); the tuner "
                         "tunes the corrected law: set it false or leave it out")

    def say(text: str) -> None:
        print(text, file=out, flush=True)

    if config.workers > 1:
        # fork would copy any torch/ROS state of the parent; spawn starts clean workers.
        with multiprocessing.get_context("spawn").Pool(config.workers) as pool:
            return _tune(config, start, lambda f, tasks: pool.map(f, tasks, chunksize=4), say)
    return _tune(config, start, map, say)


def _tune(config: TunerConfig, start: PDGains, pool_map: Callable[..., Any], say: Callable[[str], None]) -> TuneResult:
    obj = Objective(config, start, pool_map)
    rng = np.random.default_rng([config.seed, 1])  # the swarm's own stream, independent of the starts
    n_ep = len(obj.starts)
    (start_eval,) = obj.evaluate([start])
    say(
        f"tune-pd: {'with' if config.tail else 'no'} tail, {n_ep} starts x {config.duration:g} s, "
        f"tuning {', '.join(config.names)}; start reward {start_eval.reward:.1f}"
        + (f", corners failed {start_eval.corners_failed}/4" if config.corner_check else "")
        + (f", Case-1 settling {start_eval.settling:.3f} s" if config.settling_aware else "")
    )

    # The best candidate evaluated so far, for an interrupted run to show (watched only: the search
    # does not read it).
    best: dict[str, Any] = {"objective": start_eval.objective, "reward": start_eval.reward, "gains": start}

    def score(unit: np.ndarray) -> np.ndarray:
        candidates = [obj.to_gains(u) for u in unit]
        evals = obj.evaluate(candidates)
        for g, e in zip(candidates, evals, strict=True):
            if e.objective > best["objective"]:
                best.update(objective=e.objective, reward=e.reward, gains=g)
        return np.array([e.objective for e in evals])

    try:
        return _search(config, start, obj, start_eval, rng, score, say)
    except KeyboardInterrupt:
        say(f"INTERRUPTED after {obj.evaluations} evaluations: nothing written; best gains so far "
            f"(objective {best['objective']:.1f}, reward {best['reward']:.1f}; start {start_eval.objective:.1f}), "
            "as evaluated (not refined further):")
        for name, value in asdict(best["gains"]).items():
            say(f"  {name}: {str(value).lower() if isinstance(value, bool) else value}")  # (YAML's spelling)
        raise


def _search(
    config: TunerConfig, start: PDGains, obj: Objective, start_eval: Evaluation, rng: np.random.Generator,
    score: Callable[[np.ndarray], np.ndarray], say: Callable[[str], None],
) -> TuneResult:
    n_ep = len(obj.starts)

    def report(it: int, best: float) -> None:
        say(f"PSO {it:3d}/{config.iterations}: best objective {best:.1f} ({best / n_ep:.1f} per episode), "
            f"{obj.evaluations} evaluations")

    seeds = obj.to_unit(start)[None, :]
    x_best, f_best, history = pso(
        score, len(config.names), config.particles, config.iterations, rng, seeds,
        config.inertia, config.cognitive, config.social, report,
    )
    if config.nm_evals > 0:
        nm_state = {"calls": 0, "best": f_best}

        def neg(u: np.ndarray) -> float:
            value = float(score(u[None, :])[0])
            nm_state["calls"] += 1
            nm_state["best"] = max(nm_state["best"], value)
            if nm_state["calls"] % 50 == 0:
                say(f"Nelder-Mead {nm_state['calls']:4d}/{config.nm_evals}: best objective {nm_state['best']:.1f}")
            return -value

        res = minimize(
            neg, x_best, method="Nelder-Mead", bounds=[(0.0, 1.0)] * len(config.names),
            options={"maxfev": config.nm_evals, "xatol": 1e-4, "fatol": 1e-2, "adaptive": True},
        )
        if -res.fun > f_best:
            x_best, f_best = np.clip(res.x, 0.0, 1.0), float(-res.fun)
    # Ship gains rounded to 4 decimals (readable, and far below what the reward can resolve),
    # and re-score exactly those.
    gains = replace(obj.to_gains(x_best), **{n: round(getattr(obj.to_gains(x_best), n), 4) for n in config.names})
    (final,) = obj.evaluate([gains])
    if final.objective < start_eval.objective:
        # Only possible when the start lies outside the search box (its seed particle was clipped).
        say("tune-pd: nothing in the search box beats the start; keeping the start gains")
        gains, final = start, start_eval
    settle = case1_settling_time(gains, config.tail)
    result = TuneResult(
        gains=gains,
        reward=final.reward,
        objective=final.objective,
        settling=settle,
        start_gains=start,
        start_reward=start_eval.reward,
        start_settling=case1_settling_time(start, config.tail),
        corners_failed=final.corners_failed,
        start_corners_failed=start_eval.corners_failed,
        pso_history=history,
        evaluations=obj.evaluations,
    )
    say(
        f"done: reward {result.reward:.1f} (start {result.start_reward:.1f}), Case-1 p_x settling "
        f"{_fmt_s(result.settling)} (start {_fmt_s(result.start_settling)}), {obj.evaluations} evaluations"
        + (f", corners failed {result.corners_failed}/4" if config.corner_check else "")
    )
    return result


def _fmt_s(value: float | None) -> str:
    return "never" if value is None else f"{value:.3f} s"
