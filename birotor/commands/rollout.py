"""``birotor rollout``: one closed-loop run in this process (no ROS graph), written as a run file.

Same physics (:class:`sim_node.world.World`), controllers and message layouts as the ROS
graph; the file is evaluated by ``birotor eval`` exactly like a recorded one.

An existing run file of the same name is replaced (atomically, once the new one is complete); no
other file is written or removed (the new one is made under a temporary name of its own), and an
``--out`` that is one of the run's inputs (``--gains``, the policy's ``.npz`` or ``.json``) or
cannot be written is refused before the simulation starts.

Start state: ``--start PX PY`` (the rest of the state zero); without it, a ``--seed`` draws
the start from the vanilla initial-state distribution (4.18/4.19, p_max = 3) around ``--goal``, and with
neither the run starts at (2, 0), the thesis's Case 1.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from controller_nodes.base import Controller, build_controller
from sim_node.lockstep import check_start_in_box
from sim_node.params import SimConfig, VehicleParams, control_steps
from sim_node.task import InitialStateDistribution

from .checks import MAX_ROLLOUT_S, check_duration, check_positions, check_seed, say_filled_gains

DEFAULT_START = (2.0, 0.0)
PROGRESS_BAR_STEPS = 6000  # runs longer than a minute of sim time show a progress bar


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--controller", choices=("pd", "policy"), required=True, help="which control law flies")
    parser.add_argument("--tail", action="store_true", help="the vehicle with the torque-actuated tail")
    parser.add_argument("--start", nargs=2, type=float, metavar=("PX", "PY"), help="start position, m (default 2 0)")
    parser.add_argument("--goal", nargs=2, type=float, metavar=("GX", "GY"), default=(0.0, 0.0),
                        help="goal position, m (default 0 0)")
    parser.add_argument("--duration", type=float, default=4.0,
                        help=f"seconds of sim time (default %(default)s, at most {MAX_ROLLOUT_S:g})")
    parser.add_argument("--out", type=Path, metavar="RUN.mcap",
                        help="run file to write (default runs/<controller>_<tail|no_tail>.mcap)")
    parser.add_argument("--gains", type=Path, metavar="YAML", help="PD gains file (default: the shipped gains)")
    parser.add_argument("--policy", metavar="FILE", help="policy file (.npz/.json) or the name of a shipped policy")
    parser.add_argument("--seed", type=int,
                        help="recorded in the run; without --start it draws the start state around --goal")


def _controller(args: argparse.Namespace, vehicle: VehicleParams, config: SimConfig) -> Controller:
    if args.controller == "pd" and args.policy is not None:
        raise ValueError("--policy applies to --controller policy")
    if args.controller == "policy" and args.gains is not None:
        raise ValueError("--gains applies to --controller pd")
    if args.controller == "policy" and args.policy is None:
        raise ValueError("--controller policy needs --policy FILE")
    controller = build_controller(args.controller, vehicle, config, args.gains, args.policy)
    say_filled_gains("rollout", args.gains, vehicle.tail)
    return controller


def start_state(args: argparse.Namespace, vehicle: VehicleParams) -> np.ndarray:
    """The start state of ``--start`` (the rest zero), else one ``--seed`` draws (Case 2's distribution,
    p_max 3, around ``--goal``: the distribution's positions are errors, SPEC 2), else (2, 0);
    ``birotor fly`` takes it so too."""
    start = np.zeros(vehicle.state_dim)
    if args.start is not None:
        start[:2] = args.start
    elif args.seed is not None:
        start = InitialStateDistribution.vanilla(3.0).sample(np.random.default_rng(args.seed), vehicle)
        start[:2] += np.asarray(args.goal, dtype=float)
    else:
        start[:2] = DEFAULT_START
    return start


def policy_inputs(option: str, text: str | None) -> list[tuple[str, Path]]:
    """The files a policy argument reads: its ``.npz`` and its ``.json`` (none for a name that
    resolves to nothing: loading it says so)."""
    if not text:
        return []
    from controller_nodes.policy import resolve_policy

    try:
        path = resolve_policy(text)
    except ValueError:
        return []
    if path.suffix not in (".npz", ".json"):
        return [(option, path)]
    return [(option, path.with_suffix(".npz")), (f"{option} description", path.with_suffix(".json"))]


def settling_text(t_settle: float | None, start_x: float, goal_x: float) -> str:
    """The settling time as ``birotor eval`` reports it: with p_x starting at the goal the 2 % band
    is of 0 m and the figure undefined (runlog.metrics.evaluate's problem), not "never"."""
    if start_x == goal_x:
        return "undefined (p_x starts at the goal)"
    return "never" if t_settle is None else f"{t_settle:.3f} s"


def run(args: argparse.Namespace) -> int:
    from controller_nodes.runner import run as run_loop
    from runlog.metadata import run_metadata
    from runlog.metrics import settling_time_normalized, settling_time_x
    from runlog.rollout import write_trajectory
    from runlog.writer import StagedFile, prepare_output, refuse_inputs

    config = SimConfig()
    check_duration(args.duration, config.dt, MAX_ROLLOUT_S)
    check_positions(args.start, args.goal)
    check_seed(args.seed)
    vehicle = VehicleParams.for_tail(args.tail)
    start = start_state(args, vehicle)
    goal = (float(args.goal[0]), float(args.goal[1]))
    check_start_in_box((float(start[0]), float(start[1])), goal)
    controller = _controller(args, vehicle, config)  # bad gains / policy file: error before any work
    # Not a directory, its directory made (or a one-line error naming --out); after the controller loaded, so that
    # a refused controller leaves no new directory behind.
    out = prepare_output(args.out or Path("runs") / f"{args.controller}_{'tail' if vehicle.tail else 'no_tail'}.mcap")
    inputs = policy_inputs("--policy", args.policy)
    if args.gains is not None:
        inputs.append(("--gains", args.gains))
    refuse_inputs(out, inputs)  # an --out naming an input would replace it with the run
    # Written under a name of its own beside the target (a fresh directory, made now: an --out that
    # cannot be written is refused before the simulation) and renamed: a failure never leaves a half
    # file or eats an old run, and no other file (a RUN.mcap.part a cut-short flight left) is touched.
    with StagedFile(out) as staged:
        steps = control_steps(args.duration, config.dt)
        if steps >= PROGRESS_BAR_STEPS:
            from tqdm import tqdm

            with tqdm(total=steps, unit="step", desc="rollout", disable=None) as bar:  # None: off when not a tty
                traj = run_loop(controller, start, duration=args.duration, goal=goal, config=config,
                                progress=lambda k: bar.update(k - bar.n))
                bar.update(len(traj.times) - 1 - bar.n)
        else:
            traj = run_loop(controller, start, duration=args.duration, goal=goal, config=config)
        metadata = run_metadata(
            vehicle, controller.describe(), start, goal, seed=args.seed, mode="rollout", config=config,
            duration=args.duration,
        )
        stats = write_trajectory(staged.path, traj, metadata, dt=config.dt)  # the rosbag2 record names out
        replaced = os.path.lexists(out)
        staged.commit()
    t_settle = settling_time_x(traj.times, traj.states[:, 0], goal[0])
    settle = settling_text(t_settle, float(traj.states[0, 0]), goal[0])
    if traj.states[0, 1] != goal[1]:  # a start off the x axis: Case 2's figure too, |p - g| / |p(0) - g|
        t_norm = settling_time_normalized(traj.times, traj.states[:, :2], goal)
        settle += f", settling_time {'never' if t_norm is None else f'{t_norm:.3f} s'}"
    print(
        f"rollout {args.controller} {'tail' if vehicle.tail else 'no_tail'} from ({start[0]:g}, {start[1]:g}) "
        f"to ({goal[0]:g}, {goal[1]:g}): {traj.times[-1]:.2f} s, {len(traj.times) - 1} steps"
        f"{', LEFT THE BOX' if traj.terminated else ''}; total_reward {float(np.sum(traj.rewards)):.1f}, "
        f"settling_time_x {settle} -> {out} ({stats.messages} messages, {stats.bytes / 1024:.0f} KiB, "
        f"{stats.messages_per_second:.0f} msg/s)"
    )
    if replaced:  # (said, as a replaced recording of `birotor fly` into the same default name is otherwise gone unseen)
        print(f"birotor rollout: replaced the previous {out}", file=sys.stderr)
    return 0
