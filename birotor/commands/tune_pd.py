"""``birotor tune-pd``: PSO then Nelder-Mead tuning of the PD gains (thesis ch. 6.1).

Writes a gains YAML in the ros__parameters layout (:meth:`PDGains.to_yaml`) whose header
records the exact command that reproduces it, the seed, the reward and the date. The
output is checked before the (long) search starts and written atomically, so a bad path
costs nothing and an interrupted run leaves no half-written file.
"""

from __future__ import annotations

import argparse
import datetime
import os
import shlex
from dataclasses import asdict
from pathlib import Path

from controller_nodes.pd import PDGains
from training.pd_tuner import TunerConfig, tune

HELP = "PSO then Nelder-Mead tuning of the PD gains"


def configure(parser: argparse.ArgumentParser) -> None:
    d = TunerConfig()
    parser.add_argument("--tail", action="store_true", help="tune the tailed vehicle")
    parser.add_argument("--seed", type=int, default=d.seed, help="seeds the random starts and the swarm (%(default)s)")
    parser.add_argument("--particles", type=int, default=d.particles, help="PSO swarm size (%(default)s)")
    parser.add_argument("--iterations", type=int, default=d.iterations, help="PSO iterations (%(default)s)")
    parser.add_argument("--nm-evals", type=int, default=d.nm_evals, help="Nelder-Mead evaluation budget (%(default)s)")
    parser.add_argument("--starts", type=int, default=d.starts, help="random starts per evaluation (%(default)s)")
    parser.add_argument("--duration", type=float, default=d.duration, help="episode length, s (%(default)s)")
    parser.add_argument("--workers", type=int, default=d.workers, choices=(1, 2), help="processes (%(default)s)")
    parser.add_argument(
        "--no-theta-max", dest="tune_theta_max", action="store_false", help="keep theta_max fixed (default: tuned)"
    )
    parser.add_argument(
        "--no-corners", dest="corner_check", action="store_false",
        help="drop the guard that every candidate must fly home from the 4 corners of the start box",
    )
    parser.add_argument(
        "--settling-target", type=float, default=d.settling_target, metavar="S",
        help="Case-1 p_x settling-time target, s, for the tie-break (default: none)",
    )
    parser.add_argument(
        "--settling-penalty", type=float, default=d.settling_penalty, metavar="R",
        help="reward subtracted per second of Case-1 settling beyond the target (default 0: pure reward)",
    )
    parser.add_argument("--start", type=Path, metavar="YAML", help="starting gains (default: thesis Table 6.1)")
    parser.add_argument(
        "--out", type=Path, metavar="YAML", help="output gains file (default: ./pd_gains_tuned_<vehicle>.yaml)"
    )


def _command_line(args: argparse.Namespace, out: Path) -> str:
    """The full command that reproduces this run, every option explicit."""
    words = ["birotor", "tune-pd"] + (["--tail"] if args.tail else [])
    words += ["--seed", str(args.seed), "--particles", str(args.particles), "--iterations", str(args.iterations)]
    words += ["--nm-evals", str(args.nm_evals), "--starts", str(args.starts), "--duration", f"{args.duration:g}"]
    words += ["--workers", str(args.workers)]  # does not change the result (deterministic rollouts)
    words += [] if args.tune_theta_max else ["--no-theta-max"]
    words += [] if args.corner_check else ["--no-corners"]
    if args.settling_penalty > 0:
        words += ["--settling-target", f"{args.settling_target:g}", "--settling-penalty", f"{args.settling_penalty:g}"]
    if args.start is not None:
        words += ["--start", str(args.start)]
    return shlex.join([*words, "--out", str(out)])


def run(args: argparse.Namespace) -> int:
    config = TunerConfig(
        tail=args.tail, seed=args.seed, particles=args.particles, iterations=args.iterations,
        nm_evals=args.nm_evals, starts=args.starts, duration=args.duration, workers=args.workers,
        tune_theta_max=args.tune_theta_max, corner_check=args.corner_check, settling_target=args.settling_target,
        settling_penalty=args.settling_penalty,
    )
    out = args.out or Path(f"pd_gains_tuned_{'tail' if args.tail else 'no_tail'}.yaml")
    if out.is_dir():
        raise ValueError(f"--out {out} is a directory; give a file name")
    if not out.parent.resolve().is_dir():
        raise ValueError(f"--out {out}: directory {out.parent} does not exist")
    if not os.access(out.parent.resolve(), os.W_OK):
        raise ValueError(f"--out {out}: directory {out.parent} is not writable")
    start = PDGains.from_yaml(args.start, tail=args.tail) if args.start is not None else PDGains.thesis(args.tail)
    result = tune(config, start)

    def fmt(value: float | None) -> str:
        return "never" if value is None else f"{value:.3f} s"

    provenance = "\n".join([
        f"PD gains for the bi-rotor {'with' if args.tail else 'without'} tail, found by birotor tune-pd",
        f"(PSO + Nelder-Mead, thesis ch. 6.1) on {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC.",
        f"command: {_command_line(args, out)}",
        f"seed: {args.seed}",
        f"total reward over {config.starts} starts x {config.duration:g} s: {result.reward:.2f}"
        f" (starting gains {result.start_reward:.2f})",
        f"Case-1 p_x 2 % settling from (2, 0): {fmt(result.settling)} (starting gains {fmt(result.start_settling)})",
        f"evaluations: {result.evaluations}; starting gains: {args.start or 'thesis Table 6.1'}",
        *(
            [f"corners (+-{config.p_max:g}, +-{config.p_max:g}) not returned from: {result.corners_failed}/4"
             f" (starting gains {result.start_corners_failed}/4)"]
            if config.corner_check else []
        ),
    ])
    tmp = out.with_name(out.name + ".tmp")
    result.gains.to_yaml(tmp, provenance=provenance, tail=args.tail)
    PDGains.from_yaml(tmp, tail=args.tail)  # what we ship must load back
    tmp.replace(out)
    print(f"wrote {out}")
    for name, value in asdict(result.gains).items():
        print(f"  {name}: {value}")
    return 0
