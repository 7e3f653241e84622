"""Physics verification and speed: ``birotor bench converge`` and ``birotor bench sim``.

**Convergence study** (:func:`convergence_study`). The pymunk world is flown for one
second of seeded random inputs (rotor thrust commands uniform in a band of +-50 % around
hover, tail torque uniform in +-1 N m, each held for one 0.01 s control step) with the
motor model (4.27) in the loop. The *actual* thrust sequence the world applied is then
fed, piecewise constant, to the analytic model (3.8-3.10, or 4.13/4.14 with SPEC's
erratum) integrated tightly per control interval (:func:`sim_node.reference.integrate`,
rtol 1e-10, atol 1e-12). The final body-position error is tabulated against the number
of physics sub-steps per control step; its log-log slope is the scheme's order.
Chipmunk's step is explicit Euler (positions with the start-of-step velocity, then
velocities with forces applied at the start-of-step angle, thesis 4.16/4.17), so the
order is 1: the error halves when the sub-steps double.

Solver settings: the tail's ``PivotJoint`` is solved at velocity level with a
position-error bias. A single pivot between two bodies is one 2x2 block that Chipmunk
solves exactly in one iteration, and the joint drift it corrects is orders of magnitude
below the integration error; :func:`solver_study` measures this: ``space.iterations``
1, 10 or 50 agree to 1e-14; ``error_bias`` 0 (full correction each step), 1 (none) or
``max_bias`` 0 move the position error by less than 0.1 % (the joint gap, 0.13 mm at
10 sub-steps, goes from 2e-6 to 2e-4 m). pymunk's defaults are kept.

**Speed** (:func:`bench_sim`): control steps per second of ``World.step`` and of a whole
PD rollout (``controller_nodes.runner.run``), each beside bare ``pymunk.Space.step`` on
the same bodies with the same number of pymunk steps per control step, measured in the
same run, interleaved, repeated (best and median reported: the machine is shared).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from birotor.commands.checks import positive_int
from sim_node import reference
from sim_node.params import SimConfig, VehicleParams
from sim_node.world import World

CONVERGENCE_SUBSTEPS: tuple[int, ...] = (1, 2, 5, 10, 20)
# Bound on the final position error after 1 s of the random inputs at the default
# sub-steps (tests/test_reference.py asserts it): a quarter of the 2 % settling band
# of the thesis's 2 m step (4 cm), so the integration error cannot change a settling time.
DEFAULT_ERROR_BOUND = 0.01  # m

# Speed targets at the default sub-steps, control steps per second (one core).
TARGETS = {"world_no_tail": 20_000.0, "world_tail": 15_000.0, "rollout": 10_000.0}


# --- convergence ------------------------------------------------------------------------
def random_commands(
    vehicle: VehicleParams, steps: int, seed: int, thrust_band: float = 0.5, tail_torque: float = 1.0
) -> np.ndarray:
    """Seeded commands, shape (steps, command_dim): thrust U((1-b) F_h, (1+b) F_h), tail torque U(-T, T).

    The defaults stay inside the valid range (1.5 F_h = f_max at thrust-to-weight 1.5), so
    nothing is clipped and the world applies exactly these commands.
    """
    if not (isinstance(steps, int) and steps >= 1):
        raise ValueError(f"steps must be an integer >= 1, got {steps!r}")
    if not 0.0 < thrust_band <= 1.0:
        raise ValueError(f"thrust_band must be in (0, 1] (fraction of hover thrust), got {thrust_band!r}")
    if not 0.0 <= tail_torque <= vehicle.tail_torque_max:
        raise ValueError(f"tail_torque must be in [0, {vehicle.tail_torque_max}] N m, got {tail_torque!r}")
    rng = np.random.default_rng(seed)
    hover = vehicle.hover_thrust
    thrust = rng.uniform((1 - thrust_band) * hover, (1 + thrust_band) * hover, size=(steps, 2))
    thrust = np.minimum(thrust, vehicle.f_max)
    if not vehicle.tail:
        return thrust
    return np.hstack([thrust, rng.uniform(-tail_torque, tail_torque, size=(steps, 1))])


@dataclass(frozen=True)
class WorldRun:
    """A world flown open loop: states (N+1, n), actual thrusts (N, 2), largest joint gap (m)."""

    states: np.ndarray
    thrusts: np.ndarray
    joint_gap: float


def fly_open_loop(
    vehicle: VehicleParams,
    config: SimConfig,
    start: np.ndarray,
    commands: np.ndarray,
    error_bias: float | None = None,
    max_bias: float | None = None,
) -> WorldRun:
    """Step a fresh world through ``commands``; optionally override the tail joint's bias settings."""
    world = World(vehicle, config)
    for constraint in world.space.constraints:
        if error_bias is not None:
            constraint.error_bias = error_bias
        if max_bias is not None:
            constraint.max_bias = max_bias
    states = np.empty((len(commands) + 1, vehicle.state_dim))
    thrusts = np.empty((len(commands), 2))
    states[0] = world.reset(start)
    gap = 0.0
    for k, command in enumerate(commands):
        states[k + 1] = world.step(command)
        thrusts[k] = world.rotor_thrust
        if world.tail_body is not None:
            anchor = world.tail_body.local_to_world((0.0, vehicle.tail_com))
            gap = max(gap, float(anchor.get_distance(world.body.position)))
    return WorldRun(states=states, thrusts=thrusts, joint_gap=gap)


@dataclass(frozen=True)
class ConvergenceRow:
    substeps: int
    position_error: float  # m, |p_world - p_ode| of the body at the end
    max_state_error: float  # largest |x_world - x_ode| over the state entries at the end (SI units)
    joint_gap: float  # m, largest separation of the pivot's two anchors during the run
    steps_per_second: float | None = None  # World.step speed at this sub-step count (if measured)


@dataclass(frozen=True)
class ConvergenceResult:
    vehicle: VehicleParams
    seconds: float
    seed: int
    iterations: int
    rows: tuple[ConvergenceRow, ...]
    reference_final: np.ndarray = field(repr=False)

    @property
    def order(self) -> float:
        """Convergence order: minus the least-squares log-log slope of error vs sub-steps."""
        n = np.log([r.substeps for r in self.rows])
        e = np.log([max(r.position_error, 1e-300) for r in self.rows])
        return float(-np.polyfit(n, e, 1)[0])

    def error_at(self, substeps: int) -> float:
        for row in self.rows:
            if row.substeps == substeps:
                return row.position_error
        raise KeyError(f"no row for {substeps} sub-steps; have {[r.substeps for r in self.rows]}")


def convergence_study(
    vehicle: VehicleParams,
    substeps: Sequence[int] = CONVERGENCE_SUBSTEPS,
    seconds: float = 1.0,
    seed: int = 0,
    iterations: int | None = None,
    error_bias: float | None = None,
    max_bias: float | None = None,
    timing: float = 0.0,
) -> ConvergenceResult:
    """World vs tight ODE over ``seconds`` of random inputs, for each sub-step count.

    ``timing`` > 0 also measures ``World.step`` speed for that many seconds per row.
    """
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds must be a positive finite number, got {seconds!r}")
    if not substeps:
        raise ValueError("substeps must list at least one sub-step count")
    base = SimConfig() if iterations is None else SimConfig(iterations=iterations)
    steps = max(1, round(seconds / base.dt))
    commands = random_commands(vehicle, steps, seed)
    start = np.zeros(vehicle.state_dim)
    ref: np.ndarray | None = None
    ref_thrusts: np.ndarray | None = None
    rows = []
    for n in substeps:
        config = SimConfig(dt=base.dt, substeps=int(n), iterations=base.iterations)
        run = fly_open_loop(vehicle, config, start, commands, error_bias, max_bias)
        if ref is None:
            tau = commands[:, 2] if vehicle.tail else None
            ref = reference.integrate(start, run.thrusts, tau, config.dt, vehicle)
            ref_thrusts = run.thrusts
        elif ref_thrusts is not None and not np.array_equal(run.thrusts, ref_thrusts):
            # The motor model runs once per control step: sub-steps must not change the thrust.
            raise RuntimeError(f"thrust sequence differs at {n} sub-steps; the reference would not apply")
        final = run.states[-1]
        rate = world_step_rate(vehicle, config, timing)[0] if timing > 0 else None
        rows.append(
            ConvergenceRow(
                substeps=int(n),
                position_error=float(np.hypot(*(final[:2] - ref[-1, :2]))),
                max_state_error=float(np.max(np.abs(final - ref[-1]))),
                joint_gap=run.joint_gap,
                steps_per_second=rate,
            )
        )
    assert ref is not None
    return ConvergenceResult(vehicle, seconds, seed, base.iterations, tuple(rows), ref[-1].copy())


@dataclass(frozen=True)
class SolverRow:
    iterations: int
    error_bias: float | None  # None: pymunk's default (0.9^60 ~ 0.0018 of the error left after 1 s)
    max_bias: float | None  # None: pymunk's default (inf)
    position_error: float
    max_state_error: float
    joint_gap: float


def solver_study(
    substeps: int, seconds: float = 1.0, seed: int = 0, iterations: Sequence[int] = (1, 10, 50)
) -> list[SolverRow]:
    """The tailed vehicle's error at ``substeps`` for several joint-solver settings."""
    vehicle = VehicleParams.with_tail()
    rows = []
    for it in iterations:
        for error_bias, max_bias in ((None, None), (0.0, None), (1.0, None), (None, 0.0)):
            result = convergence_study(vehicle, (substeps,), seconds, seed, it, error_bias, max_bias)
            row = result.rows[0]
            rows.append(SolverRow(it, error_bias, max_bias, row.position_error, row.max_state_error, row.joint_gap))
    return rows


# --- speed ----------------------------------------------------------------------------
def _rates(fn: Callable[[], int], seconds: float, repeats: int) -> list[float]:
    """Call ``fn`` (returns the number of control steps it did) for ``seconds`` split in ``repeats``."""
    out = []
    for _ in range(repeats):
        steps, elapsed = 0, 0.0
        while elapsed < seconds / repeats or steps == 0:
            t0 = time.perf_counter()
            steps += fn()
            elapsed += time.perf_counter() - t0
        out.append(steps / elapsed)
    return out


BLOCK = 400  # control steps per timed block: one episode (task.EPISODE_STEPS)


def _world_block(world: World, commands: list[np.ndarray]) -> Callable[[], int]:
    start = np.zeros(world.vehicle.state_dim)

    def block() -> int:
        world.reset(start)  # cheap next to 400 steps; keeps every block the same flight
        step = world.step
        for command in commands:
            step(command)
        return len(commands)

    return block


def _bare_block(world: World) -> Callable[[], int]:
    space, h, n = world.space, world.config.physics_dt, world.config.substeps

    def block() -> int:
        step = space.step
        for _ in range(BLOCK):
            for _ in range(n):
                step(h)
        return BLOCK

    return block


def world_step_rate(vehicle: VehicleParams, config: SimConfig, seconds: float, repeats: int = 3) -> tuple[float, float]:
    """(best, median) control steps per second of ``World.step`` under random near-hover commands."""
    world = World(vehicle, config)
    commands = list(random_commands(vehicle, BLOCK, seed=1, thrust_band=0.2, tail_torque=0.2))
    rates = _rates(_world_block(world, commands), seconds, repeats)
    return max(rates), statistics.median(rates)


@dataclass(frozen=True)
class SpeedRow:
    what: str  # "World.step" or "PD rollout"
    tail: bool
    substeps: int
    best: float  # control steps / s
    median: float
    bare_best: float  # bare pymunk.Space.step, control steps / s (substeps pymunk steps each)
    bare_median: float
    target: float | None

    @property
    def ratio(self) -> float:
        """Bare pymunk speed over ours (best of each): how many times slower than pymunk alone."""
        return self.bare_best / self.best


def bench_sim(seconds: float = 1.0, repeats: int = 5, substeps: Sequence[int] | None = None) -> list[SpeedRow]:
    """World.step at 1 sub-step and the default, and a PD rollout at the default, both vehicles."""
    from controller_nodes.pd import PDController, PDGains
    from controller_nodes.runner import run as rollout

    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds must be a positive finite number, got {seconds!r}")
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats!r}")
    default = SimConfig()
    counts = sorted({1, default.substeps} if substeps is None else set(substeps))
    rows = []
    for tail in (False, True):
        vehicle = VehicleParams.for_tail(tail)
        key = "world_tail" if tail else "world_no_tail"
        for n in counts:
            world = World(vehicle, SimConfig(substeps=n))
            commands = list(random_commands(vehicle, BLOCK, seed=1, thrust_band=0.2, tail_torque=0.2))
            ours, bare = _interleaved(_world_block(world, commands), _bare_block(world), seconds, repeats)
            target = TARGETS[key] if n == default.substeps else None
            rows.append(SpeedRow("World.step", tail, n, *ours, *bare, target))
        controller = PDController(vehicle, PDGains.default(tail))
        world = World(vehicle, default)
        start = np.zeros(vehicle.state_dim)
        start[0] = 2.0  # Case 1: the 2 m horizontal step

        def pd_block(c: PDController = controller, w: World = world, s: np.ndarray = start) -> int:
            return len(rollout(c, s, duration=BLOCK * default.dt, world=w).times) - 1

        ours, bare = _interleaved(pd_block, _bare_block(world), seconds, repeats)
        rows.append(SpeedRow("PD rollout", tail, default.substeps, *ours, *bare, TARGETS["rollout"]))
    return rows


def _interleaved(
    ours: Callable[[], int], bare: Callable[[], int], seconds: float, repeats: int
) -> tuple[tuple[float, float], tuple[float, float]]:
    """Alternate the two measurements so both see the same machine load."""
    a, b = [], []
    for _ in range(repeats):
        a += _rates(ours, seconds / repeats, 1)
        b += _rates(bare, seconds / repeats, 1)
    return (max(a), statistics.median(a)), (max(b), statistics.median(b))


# --- command line ------------------------------------------------------------------------
def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Control steps per second of World.step (1 sub-step and the default) and of a PD rollout, "
        "for both vehicles, each beside bare pymunk.Space.step on the same bodies."
    )
    parser.add_argument("--seconds", type=_positive_float, default=1.0, help="wall time per measurement (default 1)")
    parser.add_argument("--repeats", type=positive_int, default=5, help="repeats per measurement (default 5)")
    parser.add_argument("--substeps", type=positive_int, nargs="+", help="sub-step counts for World.step")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")


def run(args: argparse.Namespace) -> int:
    rows = bench_sim(args.seconds, args.repeats, args.substeps)
    if args.json:
        print(json.dumps([{**r.__dict__, "ratio": r.ratio} for r in rows], indent=1))
        return 0
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"control steps/s (dt = {SimConfig().dt} s), best / median of {args.repeats}; "
          f"bare = pymunk.Space.step x substeps on the same bodies; load average {load}")
    print(f"{'what':<11} {'vehicle':<8} {'sub':>3} {'best':>9} {'median':>9} {'bare best':>10} {'bare med':>10} "
          f"{'bare/ours':>9}  target")
    for r in rows:
        verdict = "" if r.target is None else f"{r.target:>7,.0f} {'met' if r.median >= r.target else 'MISSED'}"
        print(f"{r.what:<11} {'tail' if r.tail else 'no tail':<8} {r.substeps:>3} {r.best:>9,.0f} {r.median:>9,.0f} "
              f"{r.bare_best:>10,.0f} {r.bare_median:>10,.0f} {r.ratio:>9.1f}  {verdict}")
    return 0


def configure_converge(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Convergence of the pymunk world to the analytic model (solve_ivp, rtol 1e-10) over 1 s of "
        "seeded random inputs, against the physics sub-steps per control step, for both vehicles."
    )
    parser.add_argument("--seconds", type=_positive_float, default=1.0, help="simulated time (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="input sequence seed (default 0)")
    parser.add_argument("--substeps", type=positive_int, nargs="+", default=list(CONVERGENCE_SUBSTEPS))
    parser.add_argument("--timing", type=float, default=0.3, help="seconds of World.step timing per row (0: none)")
    parser.add_argument("--no-solver", action="store_true", help="skip the joint-solver settings table")


def run_converge(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.timing) and args.timing >= 0):
        raise ValueError(f"--timing must be >= 0 seconds, got {args.timing!r}")
    default = SimConfig().substeps
    for tail in (False, True):
        result = convergence_study(VehicleParams.for_tail(tail), args.substeps, args.seconds, args.seed,
                                   timing=args.timing)
        print(f"{'with tail' if tail else 'no tail'}: error after {args.seconds:g} s of random inputs "
              f"(seed {args.seed}), world vs solve_ivp")
        print(f"  {'substeps':>8} {'|dp| m':>10} {'max|dx|':>10} {'joint gap m':>11} {'steps/s':>9}")
        for r in result.rows:
            rate = "" if r.steps_per_second is None else f"{r.steps_per_second:,.0f}"
            mark = "  <- default" if r.substeps == default else ""
            print(f"  {r.substeps:>8} {r.position_error:>10.3e} {r.max_state_error:>10.3e} {r.joint_gap:>11.1e} "
                  f"{rate:>9}{mark}")
        if len(result.rows) > 1:
            print(f"  order (log-log slope): {result.order:.3f}")
    if not args.no_solver:
        for n in sorted({1, default}):
            print(f"tail joint solver settings at {n} sub-step(s): |dp| m / max|dx| / joint gap m")
            for s in solver_study(n, args.seconds, args.seed):
                eb = "default" if s.error_bias is None else f"{s.error_bias:g}"
                mb = "inf" if s.max_bias is None else f"{s.max_bias:g}"
                print(f"  iterations {s.iterations:>3}  error_bias {eb:>7}  max_bias {mb:>4}:  "
                      f"{s.position_error:.4e}  {s.max_state_error:.4e}  {s.joint_gap:.1e}")
    return 0
