"""``birotor cases 1|2|3``: the thesis's experiments, evaluated from run files, beside its numbers.

Writes into ``--out`` (default ``runs/case<N>/``): ``runs/*.mcap`` (one per episode),
``plots/*.png``, ``report.md`` and ``results.json`` (``--via fly``: also ``rollout_reference/``).
They are built in a staging folder inside ``--out`` and replace the previous case's outputs
there only once complete (:class:`birotor.cases.StagedOutput`): re-running a case into the same
folder leaves exactly that run's outputs, an interrupted or failed run leaves the folder as it
was, and other files in it are kept. See :mod:`birotor.cases` for what each case flies and how
it is scored.
"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from birotor import cases


def _case(text: str) -> int:
    try:
        number = int(text)
    except ValueError:
        number = -1
    if number not in cases.CASES:
        raise argparse.ArgumentTypeError(f"unknown case {text!r}: choose 1 (horizontal step), "
                                         "2 (100 random starts) or 3 (curriculum vs vanilla)")
    return number


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("case", type=_case, metavar="1|2|3",
                        help="1: horizontal step from (2, 0); 2: random starts (Table 6.3); 3: curriculum vs vanilla")
    parser.add_argument("--via", choices=cases.VIAS, default="rollout",
                        help="rollout: in this process (default); fly: through the ROS graph of `birotor fly`")
    parser.add_argument("--out", type=Path, metavar="DIR",
                        help="output directory (default runs/case<N>); a completed run replaces the runs/, plots/, "
                             "rollout_reference/, report.md and results.json a previous one left there")
    parser.add_argument("--controllers", metavar="LIST",
                        help="comma-separated subset of pd,policy (default both; a missing policy is then skipped)")
    parser.add_argument("--vehicles", metavar="LIST",
                        help="comma-separated subset of no_tail,tail (default both; case 3 is no_tail only)")
    parser.add_argument("--episodes", type=int,
                        help=f"case 2: number of random starts (default {cases.CASE2_EPISODES})")
    parser.add_argument("--seed", type=int, help=f"case 2: seed of the random starts (default {cases.CASE2_SEED})")
    parser.add_argument("--duration", type=float, metavar="S",
                        help="seconds per run (default 4 for cases 1 and 2, 5 for case 3)")
    parser.add_argument("--policy-dir", type=Path, metavar="DIR",
                        help="where to look for policy files (default the shipped controller_nodes/policies)")
    parser.add_argument("--jobs", type=int, default=cases.MAX_WORKERS,
                        help=f"processes for flying and evaluating in process (1 or {cases.MAX_WORKERS}, "
                             "default %(default)s)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")


def _command(args: argparse.Namespace, out: Path) -> str:
    """The full, reproducible command line (every option that shaped the result)."""
    parts = ["birotor", "cases", str(args.case), "--via", args.via, "--out", str(out)]
    if args.controllers is not None:
        parts += ["--controllers", args.controllers]
    if args.vehicles is not None:
        parts += ["--vehicles", args.vehicles]
    if args.case == 2:
        parts += ["--episodes", str(args.episodes if args.episodes is not None else cases.CASE2_EPISODES),
                  "--seed", str(args.seed if args.seed is not None else cases.CASE2_SEED)]
    if args.duration is not None:
        parts += ["--duration", f"{args.duration:g}"]
    if args.policy_dir is not None:
        parts += ["--policy-dir", str(args.policy_dir)]
    if args.jobs != cases.MAX_WORKERS:
        parts += ["--jobs", str(args.jobs)]
    if args.no_plots:
        parts.append("--no-plots")
    return shlex.join(parts)


def options_from_args(args: argparse.Namespace) -> cases.CaseOptions:
    if args.case != 2:
        for name, value in (("--episodes", args.episodes), ("--seed", args.seed)):
            if value is not None:
                raise ValueError(f"{name} applies to case 2 only (case {args.case} flies from the fixed start (2, 0))")
    out = args.out if args.out is not None else Path("runs") / f"case{args.case}"
    controllers = cases.parse_controllers(args.controllers) if args.controllers is not None else cases.CONTROLLER_KINDS
    if args.policy_dir is not None and not args.policy_dir.is_dir():
        raise ValueError(f"--policy-dir {args.policy_dir} is not a directory")
    return cases.CaseOptions(
        case=args.case,
        out=out,
        via=args.via,
        controllers=controllers,
        controllers_given=args.controllers is not None,
        vehicles=cases.parse_vehicles(args.vehicles) if args.vehicles is not None else cases.VEHICLES,
        episodes=args.episodes if args.episodes is not None else cases.CASE2_EPISODES,
        seed=args.seed if args.seed is not None else cases.CASE2_SEED,
        duration=args.duration,
        policy_dir=args.policy_dir,
        jobs=args.jobs,
        plots=not args.no_plots,
        command=_command(args, out),
    )


def run(args: argparse.Namespace) -> int:
    options = options_from_args(args)
    result = cases.run_case(options)
    print()
    print(result.tables)
    print()
    print(f"report: {result.report}")
    return 0
