"""``birotor rollout``: one closed-loop run in this process (no ROS graph), written as a run file.

Same physics (:class:`sim_node.world.World`), controllers and message layouts as the ROS
graph; the file is evaluated by ``birotor eval`` exactly like a recorded one.

An existing run file of the same name is replaced (atomically, once the new one is complete).

Start state: ``--start PX PY`` (the rest of the state zero); without it, a ``--seed`` draws
the start from the vanilla initial-state distribution (4.18/4.19, p_max = 3), and with
neither the run starts at (2, 0), the thesis's Case 1.
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

import numpy as np

from sim_node.params import SimConfig, VehicleParams
from sim_node.task import InitialStateDistribution

from .checks import MAX_ROLLOUT_S, check_duration, check_in_box, check_positions, check_seed

HELP = "a run in one process, no ROS graph; writes a run file"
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
    parser.add_argument("--seed", type=int, help="recorded in the run; without --start it draws the start state")


def _controller(args: argparse.Namespace, vehicle: VehicleParams, config: SimConfig):  # -> Controller
    if args.controller == "pd":
        if args.policy is not None:
            raise ValueError("--policy applies to --controller policy")
        from controller_nodes.pd import PDController, PDGains

        gains = PDGains.load(args.gains, vehicle.tail)
        return PDController(vehicle, gains)
    if args.gains is not None:
        raise ValueError("--gains applies to --controller pd")
    if args.policy is None:
        raise ValueError("--controller policy needs --policy FILE")
    if importlib.util.find_spec("controller_nodes.policy") is None:
        raise ValueError("the policy controller is not available (controller_nodes/policy.py is missing)")
    from controller_nodes import policy as policy_module

    return policy_module.load_policy_controller(policy_module.resolve_policy(args.policy), vehicle, config)


def _start(args: argparse.Namespace, vehicle: VehicleParams) -> np.ndarray:
    start = np.zeros(vehicle.state_dim)
    if args.start is not None:
        start[:2] = args.start
    elif args.seed is not None:
        start = InitialStateDistribution.vanilla(3.0).sample(np.random.default_rng(args.seed), vehicle)
    else:
        start[:2] = DEFAULT_START
    return start


def run(args: argparse.Namespace) -> int:
    from controller_nodes.runner import run as run_loop
    from runlog.metadata import run_metadata
    from runlog.metrics import settling_time_x
    from runlog.rollout import write_trajectory

    config = SimConfig()
    check_duration(args.duration, config.dt, MAX_ROLLOUT_S)
    check_positions(args.start, args.goal)
    check_seed(args.seed)
    vehicle = VehicleParams.for_tail(args.tail)
    start = _start(args, vehicle)
    goal = (float(args.goal[0]), float(args.goal[1]))
    check_in_box((float(start[0]), float(start[1])), goal)
    out = args.out or Path("runs") / f"{args.controller}_{'tail' if vehicle.tail else 'no_tail'}.mcap"
    if out.is_dir():
        raise ValueError(f"{out} is a directory")
    controller = _controller(args, vehicle, config)  # bad gains / policy file: error before any work
    out.parent.mkdir(parents=True, exist_ok=True)

    steps = round(args.duration / config.dt)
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
    # Written next to the target and renamed: a failure never leaves a half file or eats an old run.
    part = out.with_name(out.name + ".part")
    try:
        stats = write_trajectory(part, traj, metadata, dt=config.dt)
        part.replace(out)
    finally:
        part.unlink(missing_ok=True)
    t_settle = settling_time_x(traj.times, traj.states[:, 0], goal[0])
    settle = "never" if t_settle is None else f"{t_settle:.3f} s"
    print(
        f"rollout {args.controller} {'tail' if vehicle.tail else 'no_tail'} from ({start[0]:g}, {start[1]:g}) "
        f"to ({goal[0]:g}, {goal[1]:g}): {traj.times[-1]:.2f} s, {len(traj.times) - 1} steps"
        f"{', LEFT THE BOX' if traj.terminated else ''}; total_reward {float(np.sum(traj.rewards)):.1f}, "
        f"settling_time_x {settle} -> {out} ({stats.messages} messages, {stats.bytes / 1024:.0f} KiB, "
        f"{stats.messages_per_second:.0f} msg/s)"
    )
    return 0
